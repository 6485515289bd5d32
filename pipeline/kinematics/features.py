"""Model inputs from a height sequence, a history buffer and an input (eqs. 5–8, 9a).

The anchor is the time t^m the height sequence was taken at: M_t and the buffer's x̃ (and, here, z̃)
are relative to the anchor's x and z, so the model sees the terrain and the recent motion from
where the horizon started — fixed while the horizon unrolls (eq. 5b). Inputs, in this order:
  heights  M_t − z_anchor                  (2 n_m + 1)
  history  [x − x_anchor, z − z_anchor, θ_p, θ_f, θ_r, v, ω_f, ω_r] × k, oldest first
  input    u = [v, ω_f, ω_r]
"""

import numpy as np

HISTORY_WIDTH = 8


def n_inputs(n_m: int, k: int) -> int:
    return 2 * n_m + 1 + HISTORY_WIDTH * k + 3


def plan_columns(n_m: int, k: int) -> np.ndarray:
    """The inputs that vary with an MPC plan — the history buffer and u; the heights are fixed (eq. 5b)."""
    return np.arange(2 * n_m + 1, n_inputs(n_m, k))


def make_inputs(heights: np.ndarray, anchor_xz: np.ndarray, history_abs: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Batch version: heights (N, 2n_m+1), anchor_xz (N, 2), history_abs (N, k, 8) absolute, u (N, 3)."""
    hist = history_abs.copy()
    hist[:, :, 0] -= anchor_xz[:, None, 0]
    hist[:, :, 1] -= anchor_xz[:, None, 1]
    return np.concatenate([heights - anchor_xz[:, 1:2], hist.reshape(len(hist), -1), u], axis=1)


def absolute_history(history: np.ndarray, state: np.ndarray) -> np.ndarray:
    """The dataset's B_t has x̃ = x − x_t: add x_t back."""
    out = history.copy()
    out[:, :, 0] += state[:, None, 0]
    return out


def push_history(history_abs: np.ndarray, state: np.ndarray, u: np.ndarray) -> np.ndarray:
    """B̂ recursion inside a horizon (eq. 12): drop the oldest row, append (ŝ, u)."""
    row = np.concatenate([state, u], axis=-1)[:, None, :]
    return np.concatenate([history_abs[:, 1:], row], axis=1)
