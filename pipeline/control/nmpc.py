"""Constrained neural MPC (paper Sec. III-C, eqs. 7–14, Algorithm 1), solved by SQP real-time iterations.

Problem (kept apart from the solver, acados-style):
  min_U  Σ_{j<H} ‖ŝ_j − s_ref,j‖²_W + ‖u_j − u_ff,j‖²_R + ‖ŝ_H − s_ref,H‖²_{W_e}
  s.t.   ŝ_0 = s_t, B̂_0 = B_t                                    (eq. 7b)
         ŝ_{j+1} = ŝ_j + f_θ(M_t, B̂_j, u_j),  B̂_{j+1} = push(B̂_j, ŝ_{j+1}, u_j)   (eqs. 7c, 8: the
         buffer recursion is state augmentation; M_t and the anchor are fixed over the horizon, eq. 5b)
         u_lb ≤ u_j ≤ u_ub (v_min ≤ v ≤ v_max),  s_lb ≤ ŝ_j ≤ s_ub.
Multiple shooting over w = [ŝ_1..ŝ_H, u_0..u_{H−1}]. Every entry of λ (weights, bounds, gains,
Δu_max, α_sm, v_ref) is a run-time parameter: changing it never rebuilds a CasADi function.

Solver: Gauss–Newton SQP, ``controller.solver.rti_iterations`` iterations per cycle (real-time
iterations; 3 by default) from a warm start that shifts the previous plan. The cost is quadratic in
w (its Hessian is the constant weights); each iteration linearises only the dynamics gaps — f_θ and
its Jacobian at the H stage inputs, one call of the model's linearisation (generated C by default,
``compiled_model``) — condenses the QP
  min ½ Δᵀ diag(W, R) Δ + ∇ᵀ Δ   s.t. d + D Δ = 0,  bounds on w + Δ
onto the 3H input steps by a forward recursion, solves it with DAQP and backtracks the step on the
ℓ1 merit (a full Gauss–Newton step overshoots where the learned model bends; full steps never
converge on it). The whole iteration is one CasADi function (``sqp_iteration``), called in place on
NumPy arrays: no Python between the model, the condensing, the QP and the line search. Why three
iterations: over 72 episodes (``bench=nmpc``) one leaves the closed-loop cost ~19 % above the converged
SQP's and two ~9 % (90 % interval [+1, +17] %), three are level with it (−8 % [−20, +4] %), and
three fit the 1 ms cycle.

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

import hashlib
import time
from dataclasses import dataclass, field, fields, replace
from pathlib import Path

import casadi as ca
import numpy as np
from omegaconf import DictConfig

from pipeline.control.geometric import GeometricController
from pipeline.errors import ConfigError, InputError
from pipeline.kinematics.features import HISTORY_WIDTH, absolute_history, make_inputs, n_inputs, plan_columns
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


def vm_linearisation(f: ca.Function, jac: ca.Function, horizon: int, columns: np.ndarray) -> ca.Function:
    """f_θ and its Jacobian at the H stage inputs in CasADi's virtual machine, with the signature of the
    compiled one (``pipeline.control.compiled_model``): X (n_in × H) → (F 5 × H, J block diagonal
    5H × n_v·H, stage j's Jacobian in the plan-dependent input ``columns``)."""
    X = ca.MX.sym("X", f.size1_in(0), horizon)
    J = ca.diagcat(*[jac(X[:, j])[:, list(columns)] for j in range(horizon)])
    return ca.Function("f_theta_lin_vm", [X], [f.map(horizon)(X), J], ["X"], ["F", "J"])


def model_functions(ctrl: DictConfig, weights_path: Path, n_m: int, k: int) -> tuple[ca.Function, ca.Function]:
    """The learned model's (linearisation, forward pass) over the horizon by the backend
    ``controller.solver.model``."""
    horizon, columns, backend = int(ctrl.horizon), plan_columns(n_m, k), str(ctrl.solver.model)
    if backend == "compiled":
        from pipeline.control import compiled_model

        return compiled_model.build(weights_path, horizon, columns, Path(ctrl.solver.build_dir), str(ctrl.solver.march))
    if backend == "casadi":
        f, jac, _ = learned_model(weights_path)
        return vm_linearisation(f, jac, horizon, columns), f.map(horizon)
    if backend == "l4casadi":
        f, jac = l4casadi_model(Path(weights_path), Path(ctrl.solver.build_dir) / "l4casadi")
        return vm_linearisation(f, jac, horizon, columns), f.map(horizon)
    raise ConfigError(f"controller.solver.model={backend!r}: expected compiled, casadi or l4casadi")


def l4casadi_model(weights_path: Path, build_dir: Path) -> tuple[ca.Function, ca.Function]:
    """The paper's path (optional): the torch checkpoint beside ``weights.npz`` through L4CasADi
    (libtorch, TorchScript) as f and its Jacobian. L4CasADi 2.0.0's adjoint functions fail under
    torch 2.13, so only its forward Jacobian is generated."""
    try:
        import l4casadi
    except ImportError as exc:
        raise ConfigError("controller.solver.model=l4casadi: the l4casadi package is not installed "
                          "(README, Optional extras)") from exc
    from pipeline.kinematics.model import load_checkpoint

    model, meta = load_checkpoint(weights_path.parent / "model.pt")
    name = "f_theta_l4c_" + hashlib.sha256(weights_path.read_bytes()).hexdigest()[:12]
    torch_model = l4casadi.L4CasADi(model, name=name, build_dir=str(build_dir), generate_adj1=False,
                                    generate_jac_adj1=False)
    x = ca.MX.sym("x", int(meta["n_in"]))
    y = ca.reshape(torch_model(ca.reshape(x, 1, -1)), 5, 1)  # L4CasADi takes row vectors
    return ca.Function("f_theta_l4c", [x], [y]), ca.Function("f_theta_l4c_jacobian", [x], [ca.jacobian(y, x)])


# ---------------------------------------------------------------------------------------- the problem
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


# ----------------------------------------------------------------------------------------- the solver
def sqp_iteration(problem: Problem, linearisation: ca.Function, forward: ca.Function,
                  plan: tuple[ca.Function, ca.Function], qp: str, halvings: int,
                  bounded_states: tuple[int, ...] = (0, 1, 2, 3, 4)) -> ca.Function:
    """One Gauss–Newton SQP iteration with its line search as one CasADi function, the model's
    linearisation compiled in:

        (w, m, w_ref, weights, lbw, ubw, ρ) → (w + αΔ, max bound violation of w + Δ, α)

    The cost Σ weights·(w − w_ref)² is quadratic in w. The linearised gaps d + D Δ = 0 are condensed
    onto the inputs by ``condensing`` (``Problem.condensing`` or its compiled twin): Δŝ = G Δu + g; the
    QP in Δu (3H variables: Hessian GᵀW_sG + W_u, the bounds of the ``bounded_states`` as general
    rows — an unbounded channel such as x has none —, the input box as bounds) goes to the ``qp``
    conic plugin, which raises on failure.
    The step length α is the first of 1, ½, …, 2^−halvings whose ℓ1 merit cost + ρ‖d‖₁ is below the
    merit at w (else the last): a full Gauss–Newton step overshoots where the learned model bends.
    Each trial is a forward pass of the model only, evaluated only when the longer step failed.
    """
    H, n_w = problem.horizon, problem.n_w
    ns, nu = 5 * H, 3 * H
    w, m = ca.MX.sym("w", n_w), ca.MX.sym("m", problem.L.shape[1])
    w_ref, weights, lbw, ubw = (ca.MX.sym(name, n_w) for name in ("w_ref", "weights", "lbw", "ubw"))
    rho = ca.MX.sym("rho")
    stage_inputs, condensing = plan
    F, J = linearisation(stage_inputs(w, m))
    d = problem.gap_vector(w, m, F)
    Ws, Wu = weights[:ns], weights[ns:]
    G, g, Hs = condensing(J, d, Ws)
    hessian = Hs + ca.diag(Wu)
    gradient = ca.mtimes(G.T, Ws * (w[:ns] + g - w_ref[:ns])) + Wu * (w[ns:] - w_ref[ns:])
    quiet = {"qrqp": {"print_iter": False, "print_header": False, "print_info": False},
             "qpoases": {"printLevel": "none"}, "osqp": {"osqp": {"verbose": False}}}
    rows = [5 * j + i for j in range(H) for i in sorted(bounded_states)]
    solver = ca.conic("nmpc_qp", qp, {"h": ca.Sparsity.dense(nu, nu), "a": ca.Sparsity.dense(len(rows), nu)},
                      {**quiet.get(qp, {}), "error_on_fail": True})
    sol = solver(h=hessian, g=gradient, a=G[rows, :], lba=(lbw[:ns] - w[:ns] - g)[rows],
                 uba=(ubw[:ns] - w[:ns] - g)[rows], lbx=lbw[ns:] - w[ns:], ubx=ubw[ns:] - w[ns:])
    step = ca.vertcat(ca.mtimes(G, sol["x"]) + g, sol["x"])
    # DAQP reports success on a bound no input can move (a zero row of G): the violation says so
    violation = ca.mmax(ca.fmax(ca.fmax(lbw - w - step, w + step - ubw), 0))
    search = line_search(problem, l1_merit(problem, stage_inputs, forward), halvings)
    w_next, alpha = search(w, step, m, w_ref, weights, rho, _l1_merit(w, w_ref, weights, rho, d))
    return ca.Function("sqp_iteration", [w, m, w_ref, weights, lbw, ubw, rho], [w_next, violation, alpha],
                       ["w", "m", "w_ref", "weights", "lbw", "ubw", "rho"], ["w_next", "violation", "alpha"])


def line_search(problem: Problem, trial_merit: ca.Function, halvings: int, level: int = 0) -> ca.Function:
    """(w, Δ, m, w_ref, weights, ρ, merit at w) → (w + αΔ, α), α the first of 2^−level, …, 2^−halvings
    whose ``trial_merit`` (``l1_merit``) is lower (else the last). Each level is a switch between
    accepting its step and the next level, so a trial runs only when every longer step failed."""
    args = [ca.MX.sym(name, n) for name, n in (("w", problem.n_w), ("step", problem.n_w), ("m", problem.L.shape[1]),
                                                ("w_ref", problem.n_w), ("weights", problem.n_w), ("rho", 1),
                                                ("merit", 1))]
    w, step, m, w_ref, weights, rho, merit = args
    alpha = 2.0 ** -level
    accept = ca.Function(f"accept_{level}", args, [w + alpha * step, ca.DM(alpha)])
    if level == halvings:
        return accept
    trial = trial_merit(w + alpha * step, m, w_ref, weights, rho)
    switch = ca.Function.if_else(f"search_{level}", accept, line_search(problem, trial_merit, halvings, level + 1))
    return ca.Function(f"line_search_{level}", args, switch(trial < merit, *args))


def _l1_merit(w: ca.MX, w_ref: ca.MX, weights: ca.MX, rho: ca.MX, d: ca.MX) -> ca.MX:
    """The exact-penalty merit of the line search: cost(w) + ρ ‖d(w)‖₁."""
    return ca.sum1(weights * (w - w_ref) ** 2) + rho * ca.norm_1(d)


def l1_merit(problem: Problem, stage_inputs: ca.Function, forward: ca.Function) -> ca.Function:
    """(w, m, w_ref, weights, ρ) → the merit at a trial point: the model's forward pass only."""
    w, m = ca.MX.sym("w", problem.n_w), ca.MX.sym("m", problem.L.shape[1])
    w_ref, weights, rho = ca.MX.sym("w_ref", problem.n_w), ca.MX.sym("weights", problem.n_w), ca.MX.sym("rho")
    F = forward(stage_inputs(w, m))
    return ca.Function("l1_merit", [w, m, w_ref, weights, rho],
                       [_l1_merit(w, w_ref, weights, rho, problem.gap_vector(w, m, F))])


# --------------------------------------------------------------------------------------- controller
BOUND_TOLERANCE = 1e-6  # a QP solution further outside a bound is a failed solve
COST_TERMS = ("x", "z", "pitch", "front", "rear", "v", "omega_front", "omega_rear")  # ‖ŝ − s_ref‖²_W, ‖u − u_ff‖²_R


class QpFailure(RuntimeError):
    """The QP of an SQP iteration failed (the plugin said so, or its solution breaks a bound)."""


class InPlaceCall:
    """A CasADi function evaluated on preallocated NumPy arrays through ``Function.buffer``: a plain
    call converts every NumPy argument to a DM, ~0.1 ms a call for its seven — half an iteration. The
    outputs are the same arrays on every call (copy what must outlive the next one)."""

    def __init__(self, function: ca.Function):
        self.inputs = [np.zeros(function.nnz_in(i)) for i in range(function.n_in())]
        self.outputs = [np.zeros(function.nnz_out(i)) for i in range(function.n_out())]
        self._buffer, self._evaluate = function.buffer()
        for i, array in enumerate(self.inputs):
            self._buffer.set_arg(i, memoryview(array))
        for i, array in enumerate(self.outputs):
            self._buffer.set_res(i, memoryview(array))

    def __call__(self, *args: np.ndarray | float) -> list[np.ndarray]:
        for array, value in zip(self.inputs, args, strict=True):
            array[:] = value
        self._evaluate()  # raises RuntimeError like a plain call (a failed QP: "conic process failed")
        return self.outputs


def _limited(targets: list[float], prev: float, lo: float, hi: float, du_max: float, alpha: float) -> list[float]:
    """One channel through a sequence of targets: clip to [lo, hi], change by at most Δu_max, smooth
    with α_sm, each step from the last (Python floats: this runs for 3(H + 1) values a cycle, where
    NumPy's per-call overhead would cost a tenth of the cycle)."""
    out = []
    for u in targets:  # conditional expressions: a third of the time of min/max calls
        step = (lo if u < lo else hi if u > hi else u) - prev
        prev += alpha * (-du_max if step < -du_max else du_max if step > du_max else step)
        prev = lo if prev < lo else hi if prev > hi else prev
        out.append(prev)
    return out


@dataclass
class SolveStats:
    solve_ms: list[float] = field(default_factory=list)
    cost: list[float] = field(default_factory=list)
    cost_terms: list[dict[str, float]] = field(default_factory=list)  # per cycle, by COST_TERMS
    step_sizes: list[float] = field(default_factory=list)  # α of every SQP iteration
    status: list[str] = field(default_factory=list)
    failures: int = 0
    safe_stops: int = 0


class NeuralMpc:
    """Algorithm 1's loop body: references and feedforward → SQP-RTI solve → post-processing."""

    def __init__(self, ctrl: DictConfig, robot: DictConfig, sim: DictConfig, f: ca.Function,
                 model: tuple[ca.Function, ca.Function] | None = None):
        """``model``: (linearisation X → (F, J), forward pass X → F) over this horizon (``model_functions``);
        default: CasADi's AD of ``f`` in its virtual machine."""
        self.params = NmpcParams.from_config(ctrl.params)
        self.H, self.dt = int(ctrl.horizon), float(sim.control_dt)
        n_m, k = int(sim.sensing.n_m), int(sim.sensing.history)
        self.d_m = float(sim.sensing.d_m)
        self.problem = Problem.build(f, self.H, n_m, k)
        if model is None:
            x = ca.MX.sym("x", f.size1_in(0))
            jac = ca.Function("f_jacobian", [x], [ca.jacobian(f(x), x)])
            model = vm_linearisation(f, jac, self.H, self.problem.columns), f.map(self.H)
        halvings, self.merit_penalty = int(ctrl.solver.halvings), float(ctrl.solver.merit_penalty)
        self.rti_iterations, self.step_tol = int(ctrl.solver.rti_iterations), float(ctrl.solver.step_tol)
        if halvings < 0 or self.merit_penalty <= 0 or self.rti_iterations < 1:
            raise ConfigError(f"controller.solver: halvings={halvings} must be ≥ 0, merit_penalty="
                              f"{self.merit_penalty} > 0 and rti_iterations={self.rti_iterations} ≥ 1")
        if str(ctrl.solver.model) == "compiled":  # where a C compiler is the premise
            from pipeline.control import compiled_model

            plan = compiled_model.plan_functions(self.problem.T, self.problem.L, self.problem.plan_sources,
                                                 Path(ctrl.solver.build_dir), str(ctrl.solver.march))
        else:
            plan = self.problem.stage_input_function(), self.problem.condensing()
        self.s_lb, self.s_ub = np.asarray(ctrl.state_bounds.lower, float), np.asarray(ctrl.state_bounds.upper, float)
        if self.s_lb.shape != (5,) or self.s_ub.shape != (5,) or not np.all(self.s_lb < self.s_ub):
            raise ConfigError(f"controller.state_bounds: lower={self.s_lb.tolist()} and upper={self.s_ub.tolist()} "
                              "must be 5 values each (x, z, θ_p, θ_f, θ_r) with lower < upper")
        bounded = tuple(i for i in range(5) if np.isfinite(self.s_lb[i]) or np.isfinite(self.s_ub[i]))
        self.iteration = InPlaceCall(sqp_iteration(self.problem, *model, plan, str(ctrl.solver.qp), halvings,
                                                   bounded))
        self.terminal_scale = float(ctrl.terminal_scale)
        self.rate_limit = float(robot.limits.flipper_rate)
        self.flipper_reference = GeometricController.from_config(ctrl.flipper_reference, robot, self.d_m)
        self.track_length = float(robot.track.wheel_base)
        self.deadline_ms = float(ctrl.solver.deadline_ms)
        self.v0 = float(ctrl.v0)
        self._ramp = np.arange(1, self.H + 1) / self.H  # eq. 14's ramp, reaching v_ref at stage H
        self.u_prev = np.array([self.v0, 0.0, 0.0])
        self.plan: np.ndarray | None = None       # U of the last good solve (H × 3)
        self.predicted: np.ndarray | None = None  # ŝ_1..H of the last good solve
        self.stats = SolveStats()
        self._vectors_for: NmpcParams | None = None  # the λ that solver_vectors() last built for

    def set_params(self, params: NmpcParams) -> None:
        """A guarded update of λ takes effect at the next cycle; nothing is rebuilt."""
        self.params = params.validated()

    def box(self) -> tuple[np.ndarray, np.ndarray]:
        lo = np.array([self.params.v_min, -self.rate_limit, -self.rate_limit])
        hi = np.array([self.params.v_max, self.rate_limit, self.rate_limit])
        return lo, hi

    def rate_limited(self, u: np.ndarray, prev: np.ndarray) -> np.ndarray:
        """Clip to the box, limit the change to Δu_max, smooth with α_sm (applied control and u_ff)."""
        (lo, hi), p = (b.tolist() for b in self.box()), self.params
        return np.array([_limited([float(u[i])], float(prev[i]), lo[i], hi[i], p.du_max, p.alpha_sm)[0]
                         for i in range(3)])

    def references(self, obs: Observation) -> tuple[np.ndarray, np.ndarray]:
        """(s_ref for j = 0..H, u_ff for j = 0..H−1)."""
        p, H, s = self.params, self.H, obs.state
        n_m = (len(obs.height_sequence) - 1) // 2
        # eq. 14 from the last command, reaching v_ref at the last stage (see the module docstring)
        v0 = min(max(float(self.u_prev[0]), self.v0, p.v_min), p.v_max)
        v_ramp = v0 + self._ramp * (p.v_ref - v0)
        x_ref = np.concatenate([[0.0], np.cumsum(v_ramp * self.dt)])  # relative to s_t's x
        half = self.track_length / 2
        # the ground under s_t, under x_ref and under both track ends, from M_t in one interpolation
        ground = np.interp(np.concatenate([[0.0], x_ref, x_ref + half, x_ref - half]),
                           self.flipper_reference.offsets(n_m), obs.height_sequence)
        under, front, rear = ground[1: H + 2], ground[H + 2: 2 * H + 3], ground[2 * H + 3:]
        tf, tr = self.flipper_reference.targets(obs)
        s_ref = np.column_stack([s[0] + x_ref, under + (s[1] - ground[0]), np.arctan2(front - rear, 2 * half),
                                 np.full(H + 1, tf), np.full(H + 1, tr)])
        # eq. 13 with zero reference rates, then the same box/rate limit as the applied u, per channel
        raw = (float(p.Kp_front * (tf - s[3]) - p.Kd_front * obs.rates[1]),
               float(p.Kp_rear * (tr - s[4]) - p.Kd_rear * obs.rates[2]))
        lo, hi = (b.tolist() for b in self.box())
        channels = (v_ramp.tolist(), [raw[0]] * H, [raw[1]] * H)
        u_ff = np.array([_limited(channel, prev, lo[i], hi[i], p.du_max, p.alpha_sm)
                         for i, (channel, prev) in enumerate(zip(channels, self.u_prev.tolist(), strict=True))]).T
        return s_ref, u_ff

    def solver_vectors(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(cost weights, lower, upper bounds) on w for the current λ; rebuilt only when λ changes."""
        if self._vectors_for is not self.params:
            H, p = self.H, self.params
            weights = np.concatenate([np.tile(p.W, H), np.tile(p.R, H)])
            weights[5 * (H - 1): 5 * H] = p.W * self.terminal_scale  # W_e on ŝ_H
            lo, hi = self.box()
            self._vectors = (weights, np.concatenate([np.tile(self.s_lb, H), np.tile(lo, H)]),
                             np.concatenate([np.tile(self.s_ub, H), np.tile(hi, H)]))
            self._vectors_for = self.params
        return self._vectors

    def solve(self, w0: np.ndarray, s0: np.ndarray, history_abs: np.ndarray, heights: np.ndarray,
              s_ref: np.ndarray, u_ff: np.ndarray, iterations: int, tol: float = 0.0) -> tuple[np.ndarray, dict]:
        """SQP from w0, ``iterations`` at most (stopping once max |Δw| ≤ ``tol``): (w, the cost terms of w).
        Raises QpFailure when the QP fails or its solution breaks a bound, RuntimeError
        on other CasADi errors."""
        weights, lbw, ubw = self.solver_vectors()
        w_ref = self.stacked_references(s_ref, u_ff)
        m = self.problem.measurement(s0, history_abs, heights)
        w = np.clip(w0, lbw, ubw)
        for _ in range(iterations):
            w_next, violation, alpha = self.iteration(w, m, w_ref, weights, lbw, ubw, self.merit_penalty)
            if violation[0] > BOUND_TOLERANCE:
                raise QpFailure(f"the QP's solution violates a bound by {violation[0]:.3g}")
            self.stats.step_sizes.append(float(alpha[0]))
            w_next = w_next.copy()  # the call's output array is reused
            w, step = w_next, np.max(np.abs(w_next - w))
            if step <= tol:
                break
        return w, self.cost_terms(weights * (w - w_ref) ** 2)

    @staticmethod
    def stacked_references(s_ref: np.ndarray, u_ff: np.ndarray) -> np.ndarray:
        """w_ref = [s_ref,1..H, u_ff,0..H−1], laid out like w (s_ref,0 is the measured state)."""
        return np.concatenate([s_ref[1:].ravel(), u_ff.ravel()])

    def cost_terms(self, weighted_squares: np.ndarray) -> dict[str, float]:
        """Eq. 7a term by term: the squared, weighted errors summed over the horizon per state and input."""
        H = self.H
        sums = np.concatenate([weighted_squares[: 5 * H].reshape(H, 5).sum(0),
                               weighted_squares[5 * H:].reshape(H, 3).sum(0)])
        return dict(zip(COST_TERMS, sums.tolist(), strict=True))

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
            w, terms = self.solve(self.warm_start(*args), *args, s_ref, u_ff, self.rti_iterations, self.step_tol)
            status = "success"
        except RuntimeError as exc:  # the QP failed, or another CasADi evaluation error
            w, terms = None, dict.fromkeys(COST_TERMS, float("nan"))
            failed_qp = isinstance(exc, QpFailure) or "conic process failed" in str(exc)
            status = "qp_failed" if failed_qp else f"error: {exc}"[:200]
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
        self.stats.cost.append(sum(terms.values()))
        self.stats.cost_terms.append(terms)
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
