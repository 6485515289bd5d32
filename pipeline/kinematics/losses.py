"""The control-aware training loss (Table I), in the model's normalised output units.

With r = (Δs − μ)/σ the normalised target, r̂ the model's normalised output, and the x channel
scaled by σ_x (so the x terms are in the same units as L_fit's x term):
  L_fit  = mean_i Σ_c W_fit,c (r̂ − r)²                        weighted MSE on the increments
  L_over = λ_over mean_i ((Δx̂ − Δx)/σ_x)₊²                      forward overshoot only (eq. 10)
  L_sm   = λ_sm   mean_i ((Δx̂_{i+1} − ½(Δx_i + Δx_{i−1}))/σ_x)²  align with the recent trend (eq. 12)
  L_mag  = λ_mag  mean_i Σ_c clip(Δŝ_c/σ_c; δ)²                  keep increments plausible (eq. 11)
  L_reg  = λ_reg  Σ_W ‖W‖²                                       ℓ2 on the weight matrices
Means instead of the table's sums: a constant factor, absorbed in the λ's, independent of batch size.
Type 1 = L_fit; Type 2 = L_fit + L_over + L_mag + L_reg; Type 3 = Type 2 + L_sm. A variant "3-over" is
Type 3 without L_over: the ablation's leave-one-term-out rows.
"""

from dataclasses import dataclass

import torch

TERMS_BY_TYPE = {1: ("fit",), 2: ("fit", "over", "mag", "reg"), 3: ("fit", "over", "mag", "reg", "sm")}


@dataclass(frozen=True)
class LossWeights:
    w_fit: tuple[float, ...]
    over: float
    sm: float
    mag: float
    delta: float
    reg: float


def clip(z: torch.Tensor, delta: float) -> torch.Tensor:
    """clip(z; δ) = sign(z) min(|z|, δ) (eq. 11)."""
    return torch.sign(z) * torch.clamp(z.abs(), max=delta)


def loss_terms(pred_n: torch.Tensor, target_n: torch.Tensor, out_mean: torch.Tensor, out_std: torch.Tensor,
               trend_x: torch.Tensor, weights: LossWeights, parameters: list[torch.Tensor],
               channels: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
    """Every term of Table I (weighted by its λ); pred_n/target_n (N, 5), trend_x (N,) in metres;
    ``channels`` (5,): 0 where the network's output is not used (``model.flippers=kinematic``), which
    L_fit and L_mag then leave out."""
    w_fit = torch.as_tensor(weights.w_fit, dtype=pred_n.dtype)
    if channels is not None:
        w_fit = w_fit * channels

    def reached(per_channel: torch.Tensor) -> torch.Tensor:
        return per_channel if channels is None else per_channel * channels

    pred = pred_n * out_std + out_mean
    target = target_n * out_std + out_mean
    sx = out_std[0]
    # the terms in this order: autograd sums their gradients into pred in the order they were built
    return {
        "fit": ((pred_n - target_n) ** 2 * w_fit).sum(1).mean(),
        "over": weights.over * (torch.clamp(pred[:, 0] - target[:, 0], min=0.0) / sx).pow(2).mean(),
        "sm": weights.sm * ((pred[:, 0] - trend_x) / sx).pow(2).mean(),
        "mag": weights.mag * reached(clip(pred / out_std, weights.delta).pow(2)).sum(1).mean(),
        "reg": weights.reg * sum((p**2).sum() for p in parameters),
    }


def terms_of(loss_type: int | str) -> tuple[str, ...]:
    """The terms of Type n (an int, or "n"), or of "n-term": Type n without that one term."""
    base, _, left_out = str(loss_type).partition("-")
    if not base.isdigit() or int(base) not in TERMS_BY_TYPE:
        raise ValueError(f"loss type {loss_type!r}; use 1, 2 or 3, or 'n-term' (Type n without one term)")
    terms = TERMS_BY_TYPE[int(base)]
    if left_out and left_out not in terms:
        raise ValueError(f"loss type {loss_type!r}: Type {base} has no term {left_out!r} (it has {', '.join(terms)})")
    return tuple(t for t in terms if t != left_out)


def total_loss(terms: dict[str, torch.Tensor], loss_type: int | str) -> torch.Tensor:
    return sum(terms[t] for t in terms_of(loss_type))
