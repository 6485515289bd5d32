"""Training f_θ on a dataset (Sec. V-B): Adam, mini-batches, early stopping on the validation split.

Each epoch draws, for every sample at step t, an anchor lag j ∈ [0, anchor_lags) (within its
episode): the inputs then use M_{t−j} and the buffer relative to the anchor t−j, exactly what the
model meets at stage j of an MPC horizon where M_t is frozen (eq. 5b). The trend of L_sm comes from
the two previous ground-truth x increments in B_t.
"""

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from pipeline.kinematics.dataset import Dataset
from pipeline.kinematics.features import absolute_history, make_inputs, n_inputs
from pipeline.kinematics.flippers import FlipperKinematics, check_mode
from pipeline.kinematics.losses import LossWeights, loss_terms, total_loss
from pipeline.kinematics.model import ResidualMLP, kinematic_increments
from pipeline.specs import build_spec


@dataclass
class Samples:
    """A dataset as arrays the trainer draws from."""

    heights: np.ndarray
    anchor_xz: np.ndarray
    history_abs: np.ndarray
    u: np.ndarray
    delta: np.ndarray
    trend_x: np.ndarray
    episode: np.ndarray
    step: np.ndarray

    @classmethod
    def from_dataset(cls, data: Dataset) -> "Samples":
        a = data.arrays
        hist = absolute_history(a["history"], a["state"])
        dx = np.diff(hist[:, :, 0], axis=1)  # ground-truth x increments inside B_t
        trend = 0.5 * (dx[:, -1] + dx[:, -2]) if dx.shape[1] >= 2 else dx[:, -1]
        return cls(a["height_sequence"], a["state"][:, :2], hist, a["u"], a["next_state"] - a["state"], trend,
                   a["episode"], a["step"])

    def inputs(self, lag: np.ndarray | None = None) -> np.ndarray:
        """Features with the anchor ``lag`` steps back (0: the sample's own time)."""
        idx = np.arange(len(self.u))
        if lag is not None:
            anchor = idx - lag
            ok = (anchor >= 0) & (self.step >= lag)
            ok[ok] &= self.episode[anchor[ok]] == self.episode[idx[ok]]
            idx = np.where(ok, anchor, idx)
        return make_inputs(self.heights[idx], self.anchor_xz[idx], self.history_abs, self.u)


@dataclass(frozen=True)
class Schedule:
    """``model.train``: Adam at ``lr`` on batches of ``batch_size`` for at most ``max_epochs``, stopped after
    ``patience`` epochs without a ``min_delta`` gain in the validation fit; each sample's M_t anchored up to
    ``anchor_lags`` steps back; ``threads`` torch threads."""

    lr: float
    batch_size: int
    max_epochs: int
    patience: int
    min_delta: float
    anchor_lags: int
    threads: int


@dataclass(frozen=True)
class ServoLimits:
    """``model.flipper_limits``: the flipper servo's rate (rad/s) and angle (rad) limits, the robot's."""

    rate: float
    angle: float


@dataclass(frozen=True)
class NetworkSpec:
    """``conf/model``: f_θ (a residual MLP, ``blocks`` blocks of width ``hidden``; its flipper channels
    ``flippers``: learned, kinematic or residual, ``flippers.py``), its control-aware loss (Type
    ``loss_type``, Table I; the weights of eq. 9–13) and its training schedule."""

    name: str
    hidden: int
    blocks: int
    flippers: str
    flipper_limits: ServoLimits
    loss_type: int
    loss: LossWeights
    train: Schedule

    def __post_init__(self) -> None:
        check_mode(self.flippers)

    @classmethod
    def from_config(cls, model: Mapping[str, Any]) -> "NetworkSpec":
        """``model``: ``cfg.model`` (its ``store`` and ``weights`` are the model store's, ``ModelStore``)."""
        return build_spec(cls, model, "model", ignore=("store", "weights"))


def train(spec: NetworkSpec, train_data: Dataset, val_data: Dataset, seed: int, loss_type: int | str,
          on_epoch: Callable[[int, dict[str, float]], None] | None = None) -> tuple[ResidualMLP, dict]:
    """Returns the best model (by validation fit) and a summary; ``on_epoch`` sees every epoch's metrics."""
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    tr, va = Samples.from_dataset(train_data), Samples.from_dataset(val_data)
    card = train_data.card
    n_in = n_inputs(card["n_m"], card["k"])
    flippers = FlipperKinematics.build(spec.flippers, card["control_dt"], spec.flipper_limits.rate,
                                       spec.flipper_limits.angle, card["n_m"], card["k"])
    model = ResidualMLP(n_in, spec.hidden, spec.blocks, flippers=flippers)
    t = spec.train
    lags = t.anchor_lags
    # the network's targets: the increments less κ (κ reads θ and ω, which no anchor moves)
    tr_target, va_target = (part.delta if flippers is None else
                            part.delta - kinematic_increments(torch.as_tensor(part.inputs()), flippers).numpy()
                            for part in (tr, va))
    model.set_normalisation(tr.inputs(rng.integers(0, lags, len(tr.u))), tr_target)
    channels = None if flippers is None else torch.tensor(flippers.mask)  # the outputs N reaches
    opt = torch.optim.Adam(model.parameters(), lr=t.lr)
    weights = spec.loss
    matrices = [p for n, p in model.named_parameters() if n.endswith("weight")]
    as_t = lambda v: torch.as_tensor(v, dtype=torch.float32)  # noqa: E731
    xv = as_t(va.inputs(np.random.default_rng(seed + 1).integers(0, lags, len(va.u))))
    yv = (as_t(va_target) - model.out_mean) / model.out_std
    # inputs for every anchor lag, built once (lags × N × n_in); an epoch gathers one lag per sample
    x_lags = torch.stack([as_t(tr.inputs(np.full(len(tr.u), j))) for j in range(lags)])
    y_all = (as_t(tr_target) - model.out_mean) / model.out_std
    trend_all = as_t(tr.trend_x)
    rows = torch.arange(len(tr.u))
    best, best_state, since = np.inf, None, 0
    history: list[dict[str, float]] = []
    for epoch in range(t.max_epochs):
        model.train()
        x_all = x_lags[torch.as_tensor(rng.integers(0, lags, len(tr.u))), rows]
        perm = torch.as_tensor(rng.permutation(len(tr.u)))
        sums: dict[str, float] = {}
        for i in range(0, len(perm), t.batch_size):
            b = perm[i: i + t.batch_size]
            terms = loss_terms(model.normalised(x_all[b]), y_all[b], model.out_mean, model.out_std, trend_all[b],
                               weights, matrices, channels)
            loss = total_loss(terms, loss_type)
            opt.zero_grad()
            loss.backward()
            opt.step()
            for k, v in {**terms, "total": loss}.items():
                sums[k] = sums.get(k, 0.0) + v.item() * len(b) / len(perm)
        model.eval()
        with torch.no_grad():
            sq = (model.normalised(xv) - yv) ** 2
            val_fit = float((sq if channels is None else sq * channels).sum(1).mean())
        metrics = {f"train_{k}": v for k, v in sums.items()} | {"val_fit": val_fit}
        history.append(metrics)
        if on_epoch is not None:
            on_epoch(epoch, metrics)
        if val_fit < best - t.min_delta:
            best, since = val_fit, 0
            best_state = {k: v.clone() for k, v in model.state_dict().items()}
        else:
            since += 1
            if since >= t.patience:
                break
    model.load_state_dict(best_state)
    model.eval()
    meta = {"n_in": n_in, "n_m": card["n_m"], "k": card["k"], "d_m": card["d_m"], "hidden": spec.hidden,
            "blocks": spec.blocks, "loss_type": loss_type, "seed": seed,
            "dataset_hash": card["dataset_hash"], **({} if flippers is None else {"flippers": flippers.to_meta()})}
    summary = {"epochs": len(history), "best_val_fit": best, "final_train_total": history[-1]["train_total"],
               "first_train_total": history[0]["train_total"]}
    return model, {"meta": meta, "summary": summary, "history": history}
