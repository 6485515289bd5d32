"""The neural kinematics f_θ (eq. 9a): a feedforward MLP with residual blocks and a linear 5-D head
predicting the task-state increment Δŝ. Input and output normalisation are part of the model.

Export for the MPC (no training code needed to load it), written by ``export``:
- ``model.onnx``: the whole map raw inputs (1 × n_in) → Δŝ (1 × 5), normalisation included.
- ``weights.npz``: ``in_mean, in_std`` (n_in), ``out_mean, out_std`` (5), ``W0, b0`` (input layer),
  ``W{i}, b{i}`` for residual block i = 1..blocks, ``W_head, b_head``; and ``meta`` (JSON: n_m, k,
  hidden, blocks, activation). The forward pass is
  z = (x − in_mean)/in_std;  h = tanh(W0 z + b0);  h ← h + tanh(W_i h + b_i);
  Δŝ = (W_head h + b_head) ⊙ out_std + out_mean,
composed with the flippers' kinematics when ``meta["flippers"]`` says so (``flippers.py``).
"""

import json
from pathlib import Path

import numpy as np
import torch
from torch import nn

from pipeline.errors import InputError
from pipeline.kinematics.flippers import FlipperKinematics


def kinematic_increments(x: torch.Tensor, flippers: FlipperKinematics) -> torch.Tensor:
    """κ(x) (N, 5): zero but for the flipper channels, clip(θ + clip(ω, ±ω_max)·Δt, ±θ_max) − θ."""
    theta, omega = x[:, list(flippers.theta)], x[:, list(flippers.omega)]
    rate, angle = flippers.rate_limit, flippers.angle_limit
    step = (theta + omega.clamp(-rate, rate) * flippers.dt).clamp(-angle, angle) - theta
    return torch.cat([torch.zeros_like(x[:, :3]), step], 1)


class ResidualMLP(nn.Module):
    def __init__(self, n_in: int, hidden: int, blocks: int, n_out: int = 5,
                 flippers: FlipperKinematics | None = None):
        """``flippers``: how the flipper channels compose with κ (None: the paper's, all learned)."""
        super().__init__()
        self.flippers = flippers
        if flippers is not None:
            self.register_buffer("mask", torch.tensor(flippers.mask), persistent=False)
        self.inp = nn.Linear(n_in, hidden)
        self.blocks = nn.ModuleList(nn.Linear(hidden, hidden) for _ in range(blocks))
        self.head = nn.Linear(hidden, n_out)
        for name in ("in_mean", "in_std"):
            self.register_buffer(name, torch.zeros(n_in) if name == "in_mean" else torch.ones(n_in))
        for name in ("out_mean", "out_std"):
            self.register_buffer(name, torch.zeros(n_out) if name == "out_mean" else torch.ones(n_out))

    def set_normalisation(self, x: np.ndarray, y: np.ndarray) -> None:
        for name, v in (("in_mean", x.mean(0)), ("in_std", x.std(0) + 1e-6), ("out_mean", y.mean(0)),
                        ("out_std", y.std(0) + 1e-6)):
            getattr(self, name).copy_(torch.as_tensor(v, dtype=torch.float32))

    def normalised(self, x: torch.Tensor) -> torch.Tensor:
        """The head's output in normalised units (what the losses compare)."""
        h = torch.tanh(self.inp((x - self.in_mean) / self.in_std))
        for block in self.blocks:
            h = h + torch.tanh(block(h))
        return self.head(h)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = self.normalised(x) * self.out_std + self.out_mean
        if self.flippers is None:
            return out
        return out * self.mask + kinematic_increments(x, self.flippers)

    def predict(self, x: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            return self(torch.as_tensor(x, dtype=torch.float32)).numpy().astype(float)


def export(model: ResidualMLP, meta: dict, out_dir: Path) -> list[Path]:
    out_dir.mkdir(parents=True, exist_ok=True)
    sd = {k: v.detach().numpy() for k, v in model.state_dict().items()}
    arrays = {"in_mean": sd["in_mean"], "in_std": sd["in_std"], "out_mean": sd["out_mean"], "out_std": sd["out_std"],
              "W0": sd["inp.weight"], "b0": sd["inp.bias"], "W_head": sd["head.weight"], "b_head": sd["head.bias"]}
    for i in range(len(model.blocks)):
        arrays[f"W{i + 1}"], arrays[f"b{i + 1}"] = sd[f"blocks.{i}.weight"], sd[f"blocks.{i}.bias"]
    weights = out_dir / "weights.npz"
    np.savez(weights, meta=json.dumps({**meta, "activation": "tanh"}), **arrays)
    onnx_path = out_dir / "model.onnx"
    torch.onnx.export(model.eval(), (torch.zeros(1, model.inp.in_features),), str(onnx_path),
                      input_names=["x"], output_names=["delta_s"], dynamo=False)
    torch.save({"state_dict": model.state_dict(), "meta": meta}, out_dir / "model.pt")
    return [weights, onnx_path, out_dir / "model.pt"]


def load_checkpoint(path: Path) -> tuple[ResidualMLP, dict]:
    try:
        ckpt = torch.load(path, weights_only=True)
    except Exception as exc:
        raise InputError(f"model {path}: not a readable checkpoint ({type(exc).__name__}: {exc})") from exc
    meta = ckpt["meta"]
    model = ResidualMLP(meta["n_in"], meta["hidden"], meta["blocks"], flippers=FlipperKinematics.from_meta(meta))
    model.load_state_dict(ckpt["state_dict"])
    return model.eval(), meta
