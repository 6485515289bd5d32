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
NumPy arrays: no Python between the model, the condensing, the QP and the line search. The number of
iterations is the smallest whose closed-loop cost is level with the converged SQP's (target: within
1 %, ``bench=nmpc``) inside the 1 ms cycle; docs/nmpc.md has the measurements.

A cycle's budget is that iteration count, never the wall clock: a reproducible trajectory must not
depend on how busy the machine is. A solve slower than ``controller.solver.deadline_ms`` is only
counted (``wall_deadline_overruns``); with ``controller.solver.realtime=true`` (off by default, and
then a column of the ledger's overrides) it counts as failed, as on a real robot: shifted plan, then
a safe stop.

References (GenerateReference(M)): x from the ramped speed (eq. 14), starting at the measured
speed v_0 = v_t — floored at the initial command ``controller.v0`` (from a standstill a lower
floor's ramp asks for so little progress that the robot never starts) and clipped to
[v_min, v_max] — and reaching v_ref at the last stage (from the last command instead, the reference
ran ahead of a slipping robot and the commanded speed ratcheted past v_ref);
z following the terrain under x_ref at the current clearance; pitch the terrain slope over the
track length; flipper angles the geometric controller's targets for M_t (held over the horizon).
Feedforward (eq. 13): per-pair PD on the flipper references; the speed channel is the ramp. u_ff is
clipped to the box and rate-limited/smoothed like the applied control. Table III has one Δu_max; it
limits the speed channel, and the flipper channels keep their own per-step limit
(``controller.flipper_du_max``, λ_0's Δu_max), so an edit that slows the speed does not slow the flippers.

The problem is declared in ``ocp.py``, the dynamics in ``model.py`` (and ``compiled_model.py``), the
solver in ``sqp.py``; this module is the controller that ties them together each cycle.
"""

import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import casadi as ca
import numpy as np

from pipeline.control import ocp
from pipeline.control.model import learned_model, model_functions, vm_linearisation
from pipeline.control.ocp import Problem
from pipeline.control.specs import NmpcSpec
from pipeline.control.sqp import BOUND_TOLERANCE, InPlaceCall, QpFailure, sqp_iteration
from pipeline.kinematics.features import absolute_history
from pipeline.kinematics.weights import check_compatible
from pipeline.params import COST_TERMS, LAMBDA_GROUPS, STATE_NAMES, NmpcParams
from pipeline.results import Scalar
from pipeline.sim.episode import Observation
from pipeline.sim.loop import Controller, Panel
from pipeline.tracking.rerun import Columns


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
    step_sizes: list[float] = field(default_factory=list)  # α of every SQP iteration
    status: list[str] = field(default_factory=list)
    failures: int = 0
    safe_stops: int = 0
    overruns: int = 0  # cycles slower than deadline_ms (wall clock: acted on only in real-time mode)


class NeuralMpc(Controller):
    """Algorithm 1's loop body: references and feedforward → SQP-RTI solve → post-processing."""

    panels = (Panel("/reference", "reference s_ref,1 (eq. 14)", "nmpc"),
              Panel("/nmpc", "NMPC cost and its terms (eq. 7a)", "nmpc"),
              Panel("/wall", "solve time (ms, wall clock)", "nmpc"),
              Panel("/nmpc/status", "QP status", "nmpc", "text"),
              *(Panel(f"/lambda/{group}", f"λ: {group.replace('_', ' ')}", "λ") for group in LAMBDA_GROUPS))

    def __init__(self, spec: NmpcSpec, f: ca.Function, model: tuple[ca.Function, ca.Function] | None = None):
        """``model``: (linearisation X → (F, J), forward pass X → F) over this horizon (``model_functions``);
        default: CasADi's AD of ``f`` in its virtual machine."""
        self.spec, solver = spec, spec.solver
        self.params = spec.params
        self.H, self.dt, self.d_m = spec.horizon, spec.control_dt, spec.d_m
        self.problem = Problem.build(f, self.H, spec.n_m, spec.k)
        if model is None:
            x = ca.MX.sym("x", f.size1_in(0))
            jac = ca.Function("f_jacobian", [x], [ca.jacobian(f(x), x)])
            model = vm_linearisation(f, jac, self.H, self.problem.columns), f.map(self.H)
        self.merit_penalty, self.rti_iterations, self.step_tol = solver.merit_penalty, solver.rti_iterations, \
            solver.step_tol
        if solver.model == "compiled":  # where a C compiler is the premise
            from pipeline.control import compiled_model

            plan = compiled_model.plan_functions(self.problem.T, self.problem.L, self.problem.plan_sources,
                                                 solver.build_dir, solver.march)
        else:
            plan = self.problem.stage_input_function(), self.problem.condensing()
        self.s_lb, self.s_ub = np.asarray(spec.state_bounds.lower), np.asarray(spec.state_bounds.upper)
        self.iteration = InPlaceCall(sqp_iteration(self.problem, *model, plan, solver.qp, solver.halvings,
                                                   spec.state_bounds.bounded, spec.plan_rate_limit))
        self.terminal_scale, self.rate_limit = spec.terminal_scale, spec.flipper_rate
        self.flipper_du_max, self.flipper_reference = spec.flipper_du_max, spec.flipper_reference
        self.track_length = spec.track_length
        self.deadline_ms, self.realtime = solver.deadline_ms, solver.realtime
        self.v0 = spec.v0
        self._ramp = np.arange(1, self.H + 1) / self.H  # eq. 14's ramp, reaching v_ref at stage H
        self.u_prev = np.array([self.v0, 0.0, 0.0])
        self.plan: np.ndarray | None = None       # U of the last good solve (H × 3)
        self.predicted: np.ndarray | None = None  # ŝ_1..H of the last good solve
        self.s_ref: np.ndarray | None = None      # s_ref,0..H of the last cycle (eq. 14), for the recording
        self.weighted_squares: np.ndarray | None = None  # W (ŵ − w_ref)² of the last solve: its cost terms
        self.stats = SolveStats()
        self._vectors_for: NmpcParams | None = None  # the λ that solver_vectors() last built for

    def set_params(self, params: NmpcParams) -> None:
        """A guarded update of λ takes effect at the next cycle; nothing is rebuilt."""
        self.params = params.validated()

    def box(self) -> tuple[np.ndarray, np.ndarray]:
        return ocp.input_box(self.params, self.rate_limit)

    def rate_limited(self, u: np.ndarray, prev: np.ndarray) -> np.ndarray:
        """Clip to the box, limit the change to Δu_max, smooth with α_sm (applied control and u_ff)."""
        (lo, hi), p = (b.tolist() for b in self.box()), self.params
        return np.array([_limited([float(u[i])], float(prev[i]), lo[i], hi[i], du, p.alpha_sm)[0]
                         for i, du in enumerate(self.du_limits())])

    def du_limits(self) -> tuple[float, float, float]:
        """The per-step change limit of each input channel: Δu_max on v, the fixed flipper limit on ω_f, ω_r."""
        return self.params.du_max, self.flipper_du_max, self.flipper_du_max

    def references(self, obs: Observation) -> tuple[np.ndarray, np.ndarray]:
        """(s_ref for j = 0..H, u_ff for j = 0..H−1)."""
        p, H, s = self.params, self.H, obs.state
        n_m = (len(obs.height_sequence) - 1) // 2
        # eq. 14 from the measured speed, reaching v_ref at the last stage (see the module docstring)
        v0 = min(max(float(obs.speed), self.v0, p.v_min), p.v_max)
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
        raw = (float(p.Kp_front * (tf - s[3]) - p.Kd_front * obs.front_rate),
               float(p.Kp_rear * (tr - s[4]) - p.Kd_rear * obs.rear_rate))
        lo, hi = (b.tolist() for b in self.box())
        channels = (v_ramp.tolist(), [raw[0]] * H, [raw[1]] * H)
        u_ff = np.array([_limited(channel, prev, lo[i], hi[i], du, p.alpha_sm) for i, (channel, prev, du)
                         in enumerate(zip(channels, self.u_prev.tolist(), self.du_limits(), strict=True))]).T
        return s_ref, u_ff

    def solver_vectors(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(cost weights, lower, upper bounds) on w for the current λ; rebuilt only when λ changes."""
        if self._vectors_for is not self.params:
            weights = ocp.cost_weights(self.params, self.H, self.terminal_scale)
            self._vectors = (weights, *ocp.bounds(self.s_lb, self.s_ub, self.box(), self.H))
            self._vectors_for = self.params
        return self._vectors

    def solve(self, w0: np.ndarray, s0: np.ndarray, history_abs: np.ndarray, heights: np.ndarray,
              s_ref: np.ndarray, u_ff: np.ndarray, iterations: int, tol: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """SQP from w0, ``iterations`` at most (stopping once max |Δw| ≤ ``tol``): (w, the weighted squared
        errors of w, whose sums are the cost terms). Raises QpFailure when the QP fails or its solution
        breaks a bound, RuntimeError on other CasADi errors."""
        weights, lbw, ubw = self.solver_vectors()
        w_ref = ocp.stacked_references(s_ref, u_ff)
        m = self.problem.measurement(s0, history_abs, heights)
        w = np.clip(w0, lbw, ubw)
        rate = self.rate_arguments()
        for i in range(iterations):
            w_next, violation, alpha = self.iteration(w, m, w_ref, weights, lbw, ubw, self.merit_penalty, *rate) \
                if i == 0 else self.iteration.again(w)  # only w changes within a cycle
            if violation[0] > BOUND_TOLERANCE:
                raise QpFailure(f"the QP's solution violates a bound by {violation[0]:.3g}")
            self.stats.step_sizes.append(float(alpha[0]))
            w_next = w_next.copy()  # the call's output array is reused
            w, step = w_next, np.max(np.abs(w_next - w))
            if step <= tol:
                break
        return w, weights * (w - w_ref) ** 2

    def rate_arguments(self) -> tuple[np.ndarray, ...]:
        """The iteration's ``rate`` argument with ``plan_rate_limit`` ([u_{−1}, Δu]: the last command, inside
        the box, since an edit may have moved the box past it), else none."""
        if not self.spec.plan_rate_limit:
            return ()
        return (np.concatenate([np.clip(self.u_prev, *self.box()), self.du_limits()]),)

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
        self.s_ref = s_ref
        history_abs = absolute_history(obs.history[None], obs.state[None])[0]
        args = (obs.state, history_abs, obs.height_sequence)
        try:
            w, self.weighted_squares = self.solve(self.warm_start(*args), *args, s_ref, u_ff, self.rti_iterations,
                                                  self.step_tol)
            status = "success"
        except RuntimeError as exc:  # the QP failed, or another CasADi evaluation error
            w, self.weighted_squares = None, None
            failed_qp = isinstance(exc, QpFailure) or "conic process failed" in str(exc)
            status = "qp_failed" if failed_qp else f"error: {exc}"[:200]
        elapsed = (time.perf_counter() - t0) * 1e3
        if elapsed > self.deadline_ms:
            self.stats.overruns += 1
            if self.realtime and status == "success":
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
        self.stats.status.append(status)
        return u

    def hold(self) -> np.ndarray:
        """Frozen actuation while λ is updated (Algorithm 1): the last command again, through the new
        λ's box and rate limit, so the robot neither jolts nor stops and B_t only ever holds commands
        like those of the training data; the plan, made under the old λ, is shifted by the cycle it
        spent and warm-starts the next solve."""
        self.u_prev = self.rate_limited(self.u_prev, self.u_prev)
        if self.plan is not None:
            self.plan = np.concatenate([self.plan[1:], self.plan[-1:]])
        if self.predicted is not None:
            self.predicted = np.concatenate([self.predicted[1:], self.predicted[-1:]])
        return self.u_prev.copy()

    def _fallback(self) -> None:
        """The shifted previous plan while it lasts (``plan``), then a safe stop (``plan`` None)."""
        self.predicted = None
        if self.plan is not None and len(self.plan) > 1:
            self.plan = self.plan[1:]
        else:
            self.plan = None
            self.stats.safe_stops += 1

    def log(self, cols: Columns) -> None:
        """The cycle just solved: predicted horizon and references (x–z paths), the next stage's reference
        per state, cost and its terms, solve time, status, λ."""
        if self.predicted is not None:
            path = np.column_stack([self.predicted[:, 0], np.zeros(len(self.predicted)), self.predicted[:, 1]])
            cols.strip("world/nmpc/predicted", path, 0.008, (0, 200, 255))
        if self.s_ref is not None:
            ref = self.s_ref
            cols.strip("world/nmpc/reference", np.column_stack([ref[:, 0], np.zeros(len(ref)), ref[:, 1]]),
                       0.006, (255, 0, 200))
            for name, value in zip(STATE_NAMES, ref[1], strict=True):
                cols.scalar(f"reference/{name}", value)
        self.log_params(cols)
        terms = dict.fromkeys(COST_TERMS, float("nan")) if self.weighted_squares is None else \
            ocp.cost_terms(self.weighted_squares, self.H)
        cols.scalar("nmpc/cost", sum(terms.values()))
        for name, value in terms.items():
            cols.scalar(f"nmpc/cost_terms/{name}", value)
        cols.scalar("wall/nmpc_solve_ms", self.stats.solve_ms[-1])  # /wall/*: the only non-reproducible entities
        cols.text("nmpc/status", self.stats.status[-1])

    def log_params(self, cols: Columns) -> None:
        """λ in force this cycle (every cycle, so it plots as steps), one plot per unit group."""
        values = asdict(self.params)
        for group, names in LAMBDA_GROUPS.items():
            for name in names:
                cols.scalar(f"lambda/{group}/{name}", values[name])

    def metrics(self, out_dir: Path | None = None, run: object = None) -> dict[str, Scalar]:
        """The solver's numbers for the episode's metrics.json (solve times are wall-clock)."""
        st = self.stats
        return {"solver_failures": st.failures, "safe_stops": st.safe_stops, "cycles": len(st.solve_ms),
                **({"realtime": True} if self.realtime else {}), "wall_deadline_overruns": st.overruns,
                "wall_solve_ms_median": float(np.median(st.solve_ms)),
                "wall_solve_ms_p99": float(np.percentile(st.solve_ms, 99))}


def neural_mpc(spec: NmpcSpec, weights: Path) -> NeuralMpc:
    """The NMPC with f_θ from ``weights``, linearised by the backend ``spec.solver.model``."""
    f, _, meta = learned_model(weights)
    check_compatible(meta, {"n_m": spec.n_m, "k": spec.k}, str(weights))
    return NeuralMpc(spec, f, model_functions(spec.model(weights)))
