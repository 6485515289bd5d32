"""The NMPC's optimal control problem (eqs. 7–8), declared apart from the solver (acados-style):
the multiple-shooting structure with the history buffer as state augmentation (``Problem``), the
cost weights on w (``cost_weights``, eq. 7a with W_e on the last stage), the bounds on w
(``bounds``) and the cost split into named terms (``cost_terms``).

w = [ŝ_1..ŝ_H, u_0..u_{H−1}]: state j's channel c sits at 5 j + c, input j's channel c at 5 H + 3 j + c,
in the order of ``pipeline.params.STATE_NAMES`` and ``INPUT_NAMES``.
"""

from dataclasses import dataclass

import casadi as ca
import numpy as np

from pipeline.errors import InputError
from pipeline.kinematics.features import HISTORY_WIDTH, make_inputs, n_inputs, plan_columns
from pipeline.params import COST_TERMS, NmpcParams


@dataclass
class Problem:
    """Multiple shooting over w = [ŝ_1..ŝ_H, u_0..u_{H−1}] with the buffer recursion as state augmentation.

    Stage j's model input is affine in w: x_j = T[j] w + c_j, the buffer B̂_j being the last k rows of
    the sequence [B_t, (ŝ_1, u_0), …, (ŝ_j, u_{j−1})] relative to the fixed anchor and c_j the part
    from the measurement (M_t, B_t, the anchor). T touches only the plan-dependent ``columns`` of x
    (the buffer and the input), so the dynamics gaps d_j = ŝ_{j+1} − ŝ_j − f_θ(x_j) linearise with the
    model Jacobian in those columns at H points: one call of the linearisation per SQP iteration.
    """

    horizon: int
    n_m: int
    k: int
    f: ca.Function       # n_in → 5
    T: np.ndarray        # (H, n_in, n_w) selection: x_j = T[j] w + c_j
    L: np.ndarray        # (H·n_in, n_meas): [c_0; …; c_{H−1}] = L m, m the measurement vector
    columns: np.ndarray  # the inputs T touches

    @classmethod
    def build(cls, f: ca.Function, horizon: int, n_m: int, k: int) -> "Problem":
        n_in = n_inputs(n_m, k)
        if f.size1_in(0) != n_in:
            raise InputError(f"model input size {f.size1_in(0)} does not match n_m={n_m}, k={k} "
                             f"(expects {n_in} = 2·n_m+1 + 8·k + 3)")
        H, nh = horizon, 2 * n_m + 1
        T = np.zeros((H, n_in, 8 * H))
        for j in range(H):
            for slot in range(k):  # buffer slot ← sequence index j + slot; indices ≥ k are (ŝ, u) of the plan
                seq = j + slot
                if seq >= k:
                    i = seq - k  # (ŝ_{i+1}, u_i)
                    base = nh + HISTORY_WIDTH * slot
                    T[j, base: base + 5, 5 * i: 5 * i + 5] = np.eye(5)
                    T[j, base + 5: base + 8, 5 * H + 3 * i: 5 * H + 3 * i + 3] = np.eye(3)
            T[j, n_in - 3:, 5 * H + 3 * j: 5 * H + 3 * j + 3] = np.eye(3)
        problem = cls(H, n_m, k, f, T, np.zeros((0, 0)), plan_columns(n_m, k))
        # the measured part is linear in m (heights and buffer relative to the anchor): read L off unit vectors
        n_meas = 5 + nh + HISTORY_WIDTH * k
        problem.L = np.column_stack([problem.stage_inputs(np.zeros(8 * H), *problem.unpack(e)).ravel()
                                     for e in np.eye(n_meas)])
        return problem

    @property
    def n_w(self) -> int:
        return self.T.shape[2]

    def measurement(self, s0: np.ndarray, history_abs: np.ndarray, heights: np.ndarray) -> np.ndarray:
        """m = [s_t, M_t, B_t (absolute x) row by row]: what the stage inputs take from the sensors."""
        return np.concatenate([s0, heights, np.ravel(history_abs)])

    def unpack(self, m: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        nh = 2 * self.n_m + 1
        return m[:5], m[5 + nh:].reshape(self.k, HISTORY_WIDTH), m[5: 5 + nh]

    def stage_inputs(self, w: np.ndarray, s0: np.ndarray, history_abs: np.ndarray, heights: np.ndarray) -> np.ndarray:
        """x_j for j = 0..H−1 (H × n_in), from w and the measured s_t, B_t (absolute x), M_t."""
        H, k = self.horizon, self.k
        S, U = w[: 5 * H].reshape(H, 5), w[5 * H:].reshape(H, 3)
        seq = np.vstack([history_abs, np.hstack([S, U])])
        rows = np.stack([seq[j: j + k] for j in range(H)])
        return make_inputs(np.tile(heights, (H, 1)), np.tile(s0[:2], (H, 1)), rows, U)

    def stage_input_function(self) -> ca.Function:
        """(w, m) → X, ``stage_input_matrix`` in CasADi's VM (``compiled_model.plan_functions``: as C)."""
        w, m = ca.MX.sym("w", self.n_w), ca.MX.sym("m", self.L.shape[1])
        return ca.Function("stage_inputs", [w, m], [self.stage_input_matrix(w, m)], ["w", "m"], ["X"])

    def stage_input_matrix(self, w: ca.MX, m: ca.MX) -> ca.MX:
        """The same, symbolic: X = [x_0 … x_{H−1}] (n_in × H) = T w + L m, both constant and sparse."""
        H, n_in = self.horizon, self.T.shape[1]
        vec_x = ca.mtimes(ca.sparsify(ca.DM(self.T.reshape(H * n_in, -1))), w) + \
            ca.mtimes(ca.sparsify(ca.DM(self.L)), m)
        return ca.reshape(vec_x, n_in, H)

    def rollout(self, U: np.ndarray, s0: np.ndarray, history_abs: np.ndarray, heights: np.ndarray) -> np.ndarray:
        """ŝ_1..ŝ_H (H × 5) by forward simulation of f_θ with the buffer recursion (a consistent w)."""
        H = self.horizon
        w = np.concatenate([np.tile(s0, H), np.ravel(U)])
        for j in range(H):
            x_j = self.stage_inputs(w, s0, history_abs, heights)[j]
            prev = s0 if j == 0 else w[5 * (j - 1): 5 * j]
            w[5 * j: 5 * j + 5] = prev + np.asarray(self.f(x_j)).ravel()
        return w[: 5 * H].reshape(H, 5)

    @property
    def plan_sources(self) -> np.ndarray:
        """(H, n_v): the entry of w that stage j's plan-dependent input v reads (T is a 0/1 selection),
        −1 where it reads the measured history instead."""
        select = self.T[:, self.columns, :]
        return np.where(select.any(axis=2), select.argmax(axis=2), -1)

    def jacobian_sparsity(self) -> ca.Sparsity:
        """The model linearisation's J: block diagonal, stage j's 5 × n_v block ∂f_θ/∂x_v."""
        return ca.diagcat(*[ca.Sparsity.dense(5, len(self.columns))] * self.horizon)

    def condensing(self) -> ca.Function:
        """(J, d, W_s) → (G, g, GᵀW_sG): the linearised gaps d + D Δw = 0 solved for the states,
        Δŝ = G ΔU + g, and the states' part of the condensed QP Hessian. D = [D_s D_u] with D_s unit
        block-lower-triangular, so [G g] = −D_s⁻¹ [D_u d] (a sparse QR in CasADi's VM;
        ``compiled_model.plan_functions`` runs the same elimination as a forward recursion in C)."""
        H, n_w, ns, nu = self.horizon, self.n_w, 5 * self.horizon, 3 * self.horizon
        J, d, Ws = ca.MX.sym("J", self.jacobian_sparsity()), ca.MX.sym("d", ns), ca.MX.sym("Ws", ns)
        select_plan = ca.sparsify(ca.DM(self.T[:, self.columns, :].reshape(H * len(self.columns), n_w)))
        shift = np.zeros((ns, n_w))  # ∂(ŝ_{j+1} − ŝ_j)/∂w
        shift[:, :ns] = np.eye(ns)
        shift[5:, : ns - 5] -= np.eye(ns - 5)
        D = ca.sparsify(ca.DM(shift)) - ca.mtimes(J, select_plan)
        Gg = -ca.solve(D[:, :ns], ca.horzcat(D[:, ns:], d), "qr")
        G = ca.densify(Gg[:, :nu])
        return ca.Function("condensing", [J, d, Ws], [G, Gg[:, nu], ca.mtimes(G.T, G * ca.repmat(Ws, 1, nu))],
                           ["J", "d", "Ws"], ["G", "g", "Hs"])

    def gap_vector(self, w: ca.MX, m: ca.MX, F: ca.MX) -> ca.MX:
        """d_j = ŝ_{j+1} − ŝ_j − f_θ(x_j) stacked (5H), from the model's increments F (5 × H)."""
        S = ca.reshape(w[: 5 * self.horizon], 5, self.horizon)
        return ca.vec(S - ca.horzcat(m[:5], S[:, :-1]) - F)



def cost_weights(params: NmpcParams, horizon: int, terminal_scale: float) -> np.ndarray:
    """The diagonal of eq. 7a's weights on w: W on ŝ_1..ŝ_{H−1}, W_e = terminal_scale · W on ŝ_H, R on u."""
    weights = np.concatenate([np.tile(params.W, horizon), np.tile(params.R, horizon)])
    weights[5 * (horizon - 1): 5 * horizon] = params.W * terminal_scale
    return weights


def input_box(params: NmpcParams, rate_limit: float) -> tuple[np.ndarray, np.ndarray]:
    """u_lb ≤ u ≤ u_ub: v_min ≤ v ≤ v_max, |ω_f|, |ω_r| ≤ the flipper rate limit."""
    return (np.array([params.v_min, -rate_limit, -rate_limit]), np.array([params.v_max, rate_limit, rate_limit]))


def bounds(state_lb: np.ndarray, state_ub: np.ndarray, box: tuple[np.ndarray, np.ndarray],
           horizon: int) -> tuple[np.ndarray, np.ndarray]:
    """(lower, upper) on w: s_lb ≤ ŝ_j ≤ s_ub and the input box at every stage."""
    lo, hi = box
    return (np.concatenate([np.tile(state_lb, horizon), np.tile(lo, horizon)]),
            np.concatenate([np.tile(state_ub, horizon), np.tile(hi, horizon)]))


def stacked_references(s_ref: np.ndarray, u_ff: np.ndarray) -> np.ndarray:
    """w_ref = [s_ref,1..H, u_ff,0..H−1], laid out like w (s_ref,0 is the measured state)."""
    return np.concatenate([s_ref[1:].ravel(), u_ff.ravel()])


def cost_terms(weighted_squares: np.ndarray, horizon: int) -> dict[str, float]:
    """Eq. 7a term by term: the squared, weighted errors summed over the horizon per state and input."""
    H = horizon
    sums = np.concatenate([weighted_squares[: 5 * H].reshape(H, 5).sum(0),
                           weighted_squares[5 * H:].reshape(H, 3).sum(0)])
    return dict(zip(COST_TERMS, sums.tolist(), strict=True))
