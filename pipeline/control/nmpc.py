"""Constrained neural MPC (paper Sec. III-C, eqs. 7–14, Algorithm 1), solved by SQP real-time iterations.

Problem (kept apart from the solver, acados-style):
  min_U  Σ_{j<H} ‖ŝ_j − s_ref,j‖²_W + ‖u_j − u_ff,j‖²_R + ‖ŝ_H − s_ref,H‖²_{W_e}
  s.t.   ŝ_0 = s_t, B̂_0 = B_t                                    (eq. 7b)
         ŝ_{j+1} = ŝ_j + f_θ(M_t, B̂_j, u_j),  B̂_{j+1} = push(B̂_j, ŝ_{j+1}, u_j)   (eqs. 7c, 8: the
         buffer recursion is state augmentation; M_t and the anchor are fixed over the horizon, eq. 5b)
         u_lb ≤ u_j ≤ u_ub (v_min ≤ v ≤ v_max),  s_lb ≤ ŝ_j ≤ s_ub.
Multiple shooting over w = [ŝ_1..ŝ_H, u_0..u_{H−1}]. Every entry of λ (weights, bounds, gains,
Δu_max, α_sm, v_ref) is a run-time parameter: changing it never rebuilds a CasADi function.

Solver: SQP. The cost is quadratic in w (its Hessian is the constant weights); each iteration
linearises only the dynamics gaps — f_θ and its Jacobian at the H stage inputs, one mapped CasADi
call — and solves the QP
  min ½ Δᵀ diag(W, R) Δ + ∇ᵀ Δ   s.t. d + D Δ = 0,  bounds on w + Δ   (dense; DAQP by default)
from a warm start that shifts the previous plan. One iteration per cycle is the RTI scheme.

References (GenerateReference(M)): x from the ramped speed (eq. 14), the ramp reaching v_ref at
the last stage and starting from the last command, never below v_0 (the paper's initial command) —
from the measured speed, as the paper writes, the first input equals that speed, so a robot slowed
by an obstacle never accelerates again; and a ramp from a near-zero command (after a stop or the
adaptive controller's freeze) asks for so little progress that, in front of a step, not pitching
up is cheaper than moving: the robot stalls;
z following the terrain under x_ref at the current clearance; pitch the terrain slope over the
track length; flipper angles the geometric controller's targets for M_t (held over the horizon).
Feedforward (eq. 13): per-pair PD on the flipper references; the speed channel is the ramp. u_ff is
clipped to the box and rate-limited/smoothed like the applied control.
"""

import time
from dataclasses import dataclass, field, fields, replace
from pathlib import Path

import casadi as ca
import numpy as np
from omegaconf import DictConfig

from pipeline.control.geometric import GeometricController
from pipeline.errors import ConfigError, InputError
from pipeline.kinematics.features import HISTORY_WIDTH, absolute_history, make_inputs, n_inputs
from pipeline.sim.episode import Observation


@dataclass(frozen=True)
class NmpcParams:
    """λ — the parameters the language regulator may edit (Table III)."""

    W_fwd: float
    W_z: float
    W_pitch: float
    W_front: float
    W_rear: float
    R_v: float
    R_front: float
    R_rear: float
    Kp_front: float
    Kd_front: float
    Kp_rear: float
    Kd_rear: float
    du_max: float
    alpha_sm: float
    v_ref: float
    v_min: float
    v_max: float

    @classmethod
    def from_config(cls, params: DictConfig) -> "NmpcParams":
        names = {f.name for f in fields(cls)}
        unknown = set(params) - names
        if unknown:
            raise ConfigError(f"controller.params: unknown parameter(s) {sorted(unknown)}")
        return cls(**{k: float(params[k]) for k in names}).validated()

    def validated(self) -> "NmpcParams":
        for name in ("W_fwd", "W_z", "W_pitch", "W_front", "W_rear", "R_v", "R_front", "R_rear"):
            if getattr(self, name) <= 0:
                raise ConfigError(f"controller.params.{name}={getattr(self, name)} must be > 0 (W, R ≻ 0)")
        if not self.v_min < self.v_max:
            raise ConfigError(f"controller.params: v_min={self.v_min} must be < v_max={self.v_max}")
        if not 0 < self.alpha_sm <= 1:
            raise ConfigError(f"controller.params.alpha_sm={self.alpha_sm} must be in (0, 1]")
        if self.du_max <= 0:
            raise ConfigError(f"controller.params.du_max={self.du_max} must be > 0")
        return self

    def edited(self, **changes: float) -> "NmpcParams":
        return replace(self, **changes).validated()

    @property
    def W(self) -> np.ndarray:
        return np.array([self.W_fwd, self.W_z, self.W_pitch, self.W_front, self.W_rear])

    @property
    def R(self) -> np.ndarray:
        return np.array([self.R_v, self.R_front, self.R_rear])


# ------------------------------------------------------------------------------------------ dynamics
def learned_model(weights_path: Path) -> tuple[ca.Function, ca.Function, dict]:
    """f_θ from ``weights.npz`` (format: ``pipeline.kinematics.model``) as dense MX matrix operations,
    with its Jacobian accumulated from the 5 outputs backwards (4× faster than ``ca.jacobian`` here)."""
    import json

    if not Path(weights_path).exists():
        raise InputError(f"model.weights: {weights_path} does not exist (run stage=train first)")
    w = np.load(weights_path)
    meta = json.loads(str(w["meta"]))
    x = ca.MX.sym("x", meta["n_in"])
    h = ca.tanh(ca.mtimes(ca.DM(w["W0"]), (x - ca.DM(w["in_mean"])) / ca.DM(w["in_std"])) + ca.DM(w["b0"]))
    slopes = [1 - h**2]  # tanh' of each layer, for the Jacobian
    for i in range(1, meta["blocks"] + 1):
        t = ca.tanh(ca.mtimes(ca.DM(w[f"W{i}"]), h) + ca.DM(w[f"b{i}"]))
        slopes.append(1 - t**2)
        h = h + t
    y = (ca.mtimes(ca.DM(w["W_head"]), h) + ca.DM(w["b_head"])) * ca.DM(w["out_std"]) + ca.DM(w["out_mean"])
    J = ca.DM(w["out_std"][:, None] * w["W_head"])  # ∂y/∂h_last, then back through the blocks
    for i in range(meta["blocks"], 0, -1):
        J = J + ca.mtimes(J * ca.repmat(slopes[i].T, 5, 1), ca.DM(w[f"W{i}"]))
    J = ca.mtimes(J * ca.repmat(slopes[0].T, 5, 1), ca.DM(w["W0"] / w["in_std"][None, :]))
    return ca.Function("f_theta", [x], [y]), ca.Function("f_theta_jacobian", [x], [J]), meta


def analytic_model(n_m: int, k: int, dt: float) -> ca.Function:
    """The stand-in for building and testing: increments = commanded kinematics (x += v dt, θ += ω dt)."""
    x = ca.MX.sym("x", n_inputs(n_m, k))
    u = x[-3:]
    return ca.Function("f_kinematic", [x], [ca.vertcat(u[0] * dt, 0, 0, u[1] * dt, u[2] * dt)])


# ---------------------------------------------------------------------------------------- the problem
@dataclass
class Problem:
    """Multiple shooting over w = [ŝ_1..ŝ_H, u_0..u_{H−1}] with the buffer recursion as state augmentation.

    Stage j's model input x_j is linear in w: the buffer B̂_j is the last k rows of the sequence
    [B_t, (ŝ_1, u_0), …, (ŝ_j, u_{j−1})], relative to the fixed anchor; so ∂x_j/∂w is a constant
    selection ``T[j]`` and the dynamics gaps d_j = ŝ_{j+1} − ŝ_j − f_θ(x_j) linearise with the model
    Jacobian at H points, evaluated in one mapped CasADi call.
    """

    horizon: int
    n_m: int
    k: int
    f: ca.Function       # n_in → 5
    f_map: ca.Function   # (n_in × H) → (5 × H)
    jac_map: ca.Function  # (n_in × H) → (5 × n_in·H), stage Jacobians side by side
    T: np.ndarray        # (H, n_in, n_w) selection: x_j = T[j] w + c_j

    @classmethod
    def build(cls, f: ca.Function, horizon: int, n_m: int, k: int, jac: ca.Function | None = None) -> "Problem":
        """``jac``: the model's Jacobian n_in → 5 × n_in (default: CasADi's AD of ``f``)."""
        n_in = n_inputs(n_m, k)
        if f.size1_in(0) != n_in:
            raise InputError(f"model input size {f.size1_in(0)} does not match n_m={n_m}, k={k} "
                             f"(expects {n_in} = 2·n_m+1 + 8·k + 3)")
        if jac is None:
            x = ca.MX.sym("x", n_in)
            jac = ca.Function("f_jacobian", [x], [ca.jacobian(f(x), x)])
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
        return cls(H, n_m, k, f, f.map(H), jac.map(H), T)

    def stage_inputs(self, w: np.ndarray, s0: np.ndarray, history_abs: np.ndarray, heights: np.ndarray) -> np.ndarray:
        """x_j for j = 0..H−1 (H × n_in), from w and the measured s_t, B_t (absolute x), M_t."""
        H, k = self.horizon, self.k
        S, U = w[: 5 * H].reshape(H, 5), w[5 * H:].reshape(H, 3)
        seq = np.vstack([history_abs, np.hstack([S, U])])
        rows = np.stack([seq[j: j + k] for j in range(H)])
        return make_inputs(np.tile(heights, (H, 1)), np.tile(s0[:2], (H, 1)), rows, U)

    def rollout(self, U: np.ndarray, s0: np.ndarray, history_abs: np.ndarray, heights: np.ndarray) -> np.ndarray:
        """ŝ_1..ŝ_H (H × 5) by forward simulation of f_θ with the buffer recursion (a consistent w)."""
        H = self.horizon
        w = np.concatenate([np.tile(s0, H), np.ravel(U)])
        for j in range(H):
            x_j = self.stage_inputs(w, s0, history_abs, heights)[j]
            prev = s0 if j == 0 else w[5 * (j - 1): 5 * j]
            w[5 * j: 5 * j + 5] = prev + np.asarray(self.f(x_j)).ravel()
        return w[: 5 * H].reshape(H, 5)

    def gaps(self, w: np.ndarray, s0: np.ndarray, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Dynamics gaps d (5H) and their Jacobian D (5H × 8H) at w."""
        H, n_in = self.horizon, self.T.shape[1]
        S = w[: 5 * H].reshape(H, 5)
        F = np.asarray(self.f_map(X.T)).T                            # (H, 5)
        J = np.asarray(self.jac_map(X.T)).reshape(5, H, n_in).transpose(1, 0, 2)  # (H, 5, n_in)
        prev = np.vstack([s0, S[:-1]])
        d = (S - prev - F).ravel()
        D = -np.einsum("hoi,hiw->how", J, self.T).reshape(5 * H, -1)
        D[:, : 5 * H] += np.eye(5 * H)
        D[5:, : 5 * (H - 1)] -= np.eye(5 * (H - 1))
        return d, D


# --------------------------------------------------------------------------------------- controller
@dataclass
class SolveStats:
    solve_ms: list[float] = field(default_factory=list)
    cost: list[float] = field(default_factory=list)
    status: list[str] = field(default_factory=list)
    failures: int = 0
    safe_stops: int = 0


class NeuralMpc:
    """Algorithm 1's loop body: references and feedforward → SQP-RTI solve → post-processing."""

    def __init__(self, ctrl: DictConfig, robot: DictConfig, sim: DictConfig, f: ca.Function,
                 jac: ca.Function | None = None):
        self.params = NmpcParams.from_config(ctrl.params)
        self.H, self.dt = int(ctrl.horizon), float(sim.control_dt)
        n_m, k = int(sim.sensing.n_m), int(sim.sensing.history)
        self.d_m = float(sim.sensing.d_m)
        self.problem = Problem.build(f, self.H, n_m, k, jac)
        self.terminal_scale = float(ctrl.terminal_scale)
        self.s_lb, self.s_ub = np.asarray(ctrl.state_bounds.lower, float), np.asarray(ctrl.state_bounds.upper, float)
        self.rate_limit = float(robot.limits.flipper_rate)
        self.flipper_reference = GeometricController.from_config(ctrl.flipper_reference, robot, self.d_m)
        self.track_length = float(robot.track.wheel_base)
        self.rti_iterations, self.deadline_ms = int(ctrl.solver.rti_iterations), float(ctrl.solver.deadline_ms)
        n_w, n_g = 8 * self.H, 5 * self.H
        quiet = {"qrqp": {"print_iter": False, "print_header": False, "print_info": False},
                 "qpoases": {"printLevel": "none"}, "osqp": {"osqp": {"verbose": False}}}
        qp = str(ctrl.solver.qp)
        self.qp = ca.conic("nmpc_qp", qp, {"h": ca.Sparsity.dense(n_w, n_w), "a": ca.Sparsity.dense(n_g, n_w)},
                           {**quiet.get(qp, {}), "error_on_fail": False})
        self.v0 = float(ctrl.v0)
        self.u_prev = np.array([self.v0, 0.0, 0.0])
        self.plan: np.ndarray | None = None       # U of the last good solve (H × 3)
        self.predicted: np.ndarray | None = None  # ŝ_1..H of the last good solve
        self.stats = SolveStats()

    def set_params(self, params: NmpcParams) -> None:
        """A guarded update of λ takes effect at the next cycle; nothing is rebuilt."""
        self.params = params.validated()

    def box(self) -> tuple[np.ndarray, np.ndarray]:
        lo = np.array([self.params.v_min, -self.rate_limit, -self.rate_limit])
        hi = np.array([self.params.v_max, self.rate_limit, self.rate_limit])
        return lo, hi

    def rate_limited(self, u: np.ndarray, prev: np.ndarray) -> np.ndarray:
        """Clip to the box, limit the change to Δu_max, smooth with α_sm (applied control and u_ff)."""
        lo, hi = self.box()
        p = self.params
        u = prev + np.clip(np.clip(u, lo, hi) - prev, -p.du_max, p.du_max)
        return np.clip(p.alpha_sm * u + (1 - p.alpha_sm) * prev, lo, hi)

    def references(self, obs: Observation) -> tuple[np.ndarray, np.ndarray]:
        """(s_ref for j = 0..H, u_ff for j = 0..H−1)."""
        p, H, s = self.params, self.H, obs.state
        n_m = (len(obs.height_sequence) - 1) // 2
        offsets = np.arange(-n_m, n_m + 1) * self.d_m

        def ground(x: np.ndarray) -> np.ndarray:
            return np.interp(x - s[0], offsets, obs.height_sequence)

        # eq. 14 from the last command, reaching v_ref at the last stage (see the module docstring)
        v0 = float(np.clip(max(self.u_prev[0], self.v0), p.v_min, p.v_max))
        v_ramp = v0 + np.arange(1, H + 1) / H * (p.v_ref - v0)
        x_ref = s[0] + np.concatenate([[0.0], np.cumsum(v_ramp * self.dt)])
        clearance = s[1] - ground(np.array([s[0]]))[0]
        half = self.track_length / 2
        pitch_ref = np.arctan2(ground(x_ref + half) - ground(x_ref - half), 2 * half)
        tf, tr = self.flipper_reference.targets(obs)
        s_ref = np.column_stack([x_ref, ground(x_ref) + clearance, pitch_ref, np.full(H + 1, tf), np.full(H + 1, tr)])
        u_ff, prev = np.zeros((H, 3)), self.u_prev
        for j in range(H):  # eq. 13 with zero reference rates, then the same box/rate limit as u
            raw = np.array([v_ramp[j], p.Kp_front * (tf - s[3]) - p.Kd_front * obs.rates[1],
                            p.Kp_rear * (tr - s[4]) - p.Kd_rear * obs.rates[2]])
            prev = u_ff[j] = self.rate_limited(raw, prev)
        return s_ref, u_ff

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        lo, hi = self.box()
        return (np.concatenate([np.tile(self.s_lb, self.H), np.tile(lo, self.H)]),
                np.concatenate([np.tile(self.s_ub, self.H), np.tile(hi, self.H)]))

    def solve(self, w0: np.ndarray, s0: np.ndarray, history_abs: np.ndarray, heights: np.ndarray,
              s_ref: np.ndarray, u_ff: np.ndarray, iterations: int) -> tuple[np.ndarray, float, str]:
        """Gauss–Newton SQP from w0; the cost is quadratic in w, so its Hessian is the constant weights."""
        H, p = self.H, self.params
        weights = np.concatenate([np.tile(p.W, H), np.tile(p.R, H)])
        weights[5 * (H - 1): 5 * H] = p.W * self.terminal_scale  # W_e on ŝ_H
        w_ref = np.concatenate([s_ref[1:].ravel(), u_ff.ravel()])
        lbx, ubx = self.bounds()
        w = np.clip(w0, lbx, ubx)
        for _ in range(iterations):
            d, D = self.problem.gaps(w, s0, self.problem.stage_inputs(w, s0, history_abs, heights))
            sol = self.qp(h=np.diag(weights), g=weights * (w - w_ref), a=D, lbx=lbx - w, ubx=ubx - w, lba=-d, uba=-d)
            if not self.qp.stats()["success"]:
                return w, float("nan"), "qp_failed"
            w = w + np.asarray(sol["x"]).ravel()
        cost = float(np.sum(weights * (w - w_ref) ** 2))
        return w, cost, "success"

    def warm_start(self, s0: np.ndarray, history_abs: np.ndarray, heights: np.ndarray) -> np.ndarray:
        """The previous solution shifted by one stage (last stage repeated); else a rollout holding u_{t−1}."""
        if self.plan is None or self.predicted is None:
            U = np.tile(self.plan[0] if self.plan is not None else self.u_prev, (self.H, 1))
            S = self.problem.rollout(U, s0, history_abs, heights)
        else:
            U = np.concatenate([self.plan[1:], self.plan[-1:]])
            S = np.concatenate([self.predicted[1:], self.predicted[-1:]])
        return np.concatenate([S.ravel(), U.ravel()])

    def __call__(self, obs: Observation) -> np.ndarray:
        t0 = time.perf_counter()
        s_ref, u_ff = self.references(obs)
        history_abs = absolute_history(obs.history[None], obs.state[None])[0]
        args = (obs.state, history_abs, obs.height_sequence)
        try:
            w, cost, status = self.solve(self.warm_start(*args), *args, s_ref, u_ff, self.rti_iterations)
        except RuntimeError as exc:  # a CasADi evaluation error
            w, cost, status = None, float("nan"), f"error: {exc}"[:200]
        elapsed = (time.perf_counter() - t0) * 1e3
        if status == "success" and elapsed > self.deadline_ms:
            status = "deadline"
        if status == "success" and np.all(np.isfinite(w)):
            self.plan, self.predicted = w[5 * self.H:].reshape(self.H, 3), w[: 5 * self.H].reshape(self.H, 5)
        else:
            self.stats.failures += 1
            self._fallback()
        # no plan left: a safe stop, straight to zero (not through the v_min box or the rate limit)
        u = self.rate_limited(self.plan[0], self.u_prev) if self.plan is not None else np.zeros(3)
        if not np.all(np.isfinite(u)):  # never a NaN command
            u = np.zeros(3)
        self.u_prev = u
        self.stats.solve_ms.append(elapsed)
        self.stats.cost.append(cost)
        self.stats.status.append(status)
        return u

    def hold(self) -> np.ndarray:
        """Frozen actuation while λ is updated (Algorithm 1): a zero command; the plan, made under the
        old λ, is dropped, so the next cycle warm-starts from a rollout."""
        self.u_prev, self.plan, self.predicted = np.zeros(3), None, None
        return self.u_prev.copy()

    def _fallback(self) -> None:
        """The shifted previous plan while it lasts (``plan``), then a safe stop (``plan`` None)."""
        self.predicted = None
        if self.plan is not None and len(self.plan) > 1:
            self.plan = self.plan[1:]
        else:
            self.plan = None
            self.stats.safe_stops += 1
