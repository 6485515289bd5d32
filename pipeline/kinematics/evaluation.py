"""Open-loop rollout evaluation with the paper's window protocol (Sec. V-C).

Each test trajectory of length T is split into S = ⌊T/H⌋ non-overlapping windows. At a window
start the height sequence and the buffer are frozen; the model rolls open-loop for j = 1..H with the
recorded inputs, updating B̂ with its own predictions (eq. 12); per step j and component, the RMSE
across all windows against the recorded states. The commanded-kinematics reference (no learning):
x advances by v·Δt, the flippers by ω·Δt, z and pitch stay.
"""

from collections.abc import Callable

import numpy as np

from pipeline.kinematics.dataset import Dataset
from pipeline.kinematics.features import absolute_history, make_inputs, push_history
from pipeline.params import STATE_NAMES

Predictor = Callable[[np.ndarray], np.ndarray]  # model inputs (N, n_in) → Δŝ (N, 5)


def windows(data: Dataset, horizon: int) -> list[np.ndarray]:
    """Row indices of each window: H + 1 consecutive steps (start state and H targets) per window."""
    a = data.arrays
    out = []
    for ep in np.unique(a["episode"]):
        rows = np.flatnonzero(a["episode"] == ep)
        rows = rows[np.argsort(a["step"][rows])]
        for s in range(len(rows) // horizon):
            w = rows[s * horizon: (s + 1) * horizon]
            if len(w) == horizon and np.all(np.diff(a["step"][w]) == 1):
                out.append(w)
    return out


def rollout(data: Dataset, rows: np.ndarray, predict: Predictor | None, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Predicted and true states at j = 1..H for a batch of windows ``rows`` (W, H); None: kinematics."""
    a = data.arrays
    start = rows[:, 0]
    state = a["state"][start].copy()
    hist = absolute_history(a["history"][start], a["state"][start])
    heights, anchor = a["height_sequence"][start], a["state"][start, :2]
    preds, truths = [], []
    for j in range(rows.shape[1]):
        u = a["u"][rows[:, j]]
        if predict is None:
            delta = np.zeros_like(state)
            delta[:, 0], delta[:, 3], delta[:, 4] = u[:, 0] * dt, u[:, 1] * dt, u[:, 2] * dt
        else:
            delta = predict(make_inputs(heights, anchor, hist, u))
        state = state + delta
        hist = push_history(hist, state, u)
        preds.append(state)
        truths.append(a["next_state"][rows[:, j]])
    return np.stack(preds, 1), np.stack(truths, 1)


def per_step_rmse(data: Dataset, predict: Predictor | None, horizon: int, dt: float) -> dict[str, np.ndarray]:
    """{component: RMSE at j = 1..H} across all windows of ``data``."""
    w = windows(data, horizon)
    if not w:
        raise ValueError(f"no complete window of H={horizon} steps in the evaluation data")
    pred, truth = rollout(data, np.stack(w), predict, dt)
    err = pred - truth
    return {name: np.sqrt(np.mean(err[:, :, c] ** 2, axis=0)) for c, name in enumerate(STATE_NAMES)}


def horizon_score(data: Dataset, predict: Predictor, horizon: int, dt: float) -> float:
    """One number to choose loss weights by (lower is better): the step-H RMSE of each component as a
    fraction of the RMS of that component's motion over the horizon, s_{t+H} − s_t, averaged over the
    five components — dimensionless, so x, z, pitch and the flippers weigh alike."""
    w = np.stack(windows(data, horizon))
    pred, truth = rollout(data, w, predict, dt)
    motion = np.sqrt(np.mean((truth[:, -1] - data.arrays["state"][w[:, 0]]) ** 2, axis=0))
    return float(np.mean(np.sqrt(np.mean((pred[:, -1] - truth[:, -1]) ** 2, axis=0)) / motion))
