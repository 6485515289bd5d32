"""The NMPC's solver: one Gauss–Newton SQP iteration with its ℓ1-merit line search as one CasADi
function (``sqp_iteration``), evaluated in place on NumPy arrays (``InPlaceCall``).
"""

import casadi as ca
import numpy as np

from pipeline.control.ocp import Problem

BOUND_TOLERANCE = 1e-6  # a QP solution further outside a bound is a failed solve


def sqp_iteration(problem: Problem, linearisation: ca.Function, forward: ca.Function,
                  plan: tuple[ca.Function, ca.Function], qp: str, halvings: int,
                  bounded_states: tuple[int, ...] = (0, 1, 2, 3, 4), plan_rate_limit: bool = False) -> ca.Function:
    """One Gauss–Newton SQP iteration with its line search as one CasADi function, the model's
    linearisation compiled in:

        (w, m, w_ref, weights, lbw, ubw, ρ[, rate]) → (w + αΔ, max bound violation of w + Δ, α)

    The cost Σ weights·(w − w_ref)² is quadratic in w. The linearised gaps d + D Δ = 0 are condensed
    onto the inputs by ``condensing`` (``Problem.condensing`` or its compiled twin): Δŝ = G Δu + g; the
    QP in Δu (3H variables: Hessian GᵀW_sG + W_u, the bounds of the ``bounded_states`` as general
    rows — an unbounded channel such as x has none —, the input box as bounds) goes to the ``qp``
    conic plugin, which raises on failure. With ``plan_rate_limit`` the plan obeys the applied
    control's rate limit too, |u_j − u_{j−1}| ≤ Δu per channel from u_{−1} (``rate`` = [u_{−1}, Δu]),
    as rows of the QP: the paper limits only the applied control, and a plan free to jump between
    stages can zig-zag where the learned model was never trained, deferring every first move.
    The step length α is the first of 1, ½, …, 2^−halvings whose ℓ1 merit cost + ρ‖d‖₁ is below the
    merit at w (else the last): a full Gauss–Newton step overshoots where the learned model bends.
    Each trial is a forward pass of the model only, evaluated only when the longer step failed.
    """
    w, m = ca.MX.sym("w", problem.n_w), ca.MX.sym("m", problem.L.shape[1])
    w_ref, weights, lbw, ubw = (ca.MX.sym(name, problem.n_w) for name in ("w_ref", "weights", "lbw", "ubw"))
    rho = ca.MX.sym("rho")
    rate = ca.MX.sym("rate", 6) if plan_rate_limit else None
    d, G, g, qp_args = condensed_qp(problem, linearisation, plan, bounded_states, w, m, w_ref, weights, lbw, ubw,
                                    rate)
    sol = qp_solver(qp, qp_args)(**qp_args)
    step = ca.vertcat(ca.mtimes(G, sol["x"]) + g, sol["x"])
    # DAQP reports success on a bound no input can move (a zero row of G): the violation says so
    violation = ca.mmax(ca.fmax(ca.fmax(lbw - w - step, w + step - ubw), 0))
    search = line_search(problem, l1_merit(problem, plan[0], forward), halvings)
    w_next, alpha = search(w, step, m, w_ref, weights, rho, _l1_merit(w, w_ref, weights, rho, d))
    inputs = {"w": w, "m": m, "w_ref": w_ref, "weights": weights, "lbw": lbw, "ubw": ubw, "rho": rho,
              **({"rate": rate} if rate is not None else {})}
    return ca.Function("sqp_iteration", list(inputs.values()), [w_next, violation, alpha], list(inputs),
                       ["w_next", "violation", "alpha"])


def condensed_qp(problem: Problem, linearisation: ca.Function, plan: tuple[ca.Function, ca.Function],
                 bounded_states: tuple[int, ...], w: ca.MX, m: ca.MX, w_ref: ca.MX, weights: ca.MX, lbw: ca.MX,
                 ubw: ca.MX, rate: ca.MX | None = None) -> tuple[ca.MX, ca.MX, ca.MX, dict[str, ca.MX]]:
    """The iteration's QP at w, symbolic: (gaps d, G, g, the conic's arguments h, g, a, lba, uba, lbx, ubx);
    with ``rate`` ([u_{−1}, Δu]) the rows |u_j − u_{j−1}| ≤ Δu below the state bounds' rows."""
    H = problem.horizon
    ns = 5 * H
    stage_inputs, condensing = plan
    F, J = linearisation(stage_inputs(w, m))
    d = problem.gap_vector(w, m, F)
    Ws, Wu = weights[:ns], weights[ns:]
    G, g, Hs = condensing(J, d, Ws)
    hessian = Hs + ca.diag(Wu)
    gradient = ca.mtimes(G.T, Ws * (w[:ns] + g - w_ref[:ns])) + Wu * (w[ns:] - w_ref[ns:])
    rows = [5 * j + i for j in range(H) for i in sorted(bounded_states)]
    a, lba, uba = G[rows, :], (lbw[:ns] - w[:ns] - g)[rows], (ubw[:ns] - w[:ns] - g)[rows]
    if rate is not None:  # D Δu with D the stage difference: (u_j + Δ_j) − (u_{j−1} + Δ_{j−1}) within ±Δu
        nu = 3 * H
        difference = ca.DM.eye(nu) - ca.DM(np.eye(nu, k=-3))
        change = w[ns:] - ca.vertcat(rate[:3], w[ns: ns + nu - 3])
        du = ca.repmat(rate[3:], H, 1)
        a, lba, uba = ca.vertcat(a, difference), ca.vertcat(lba, -du - change), ca.vertcat(uba, du - change)
    return d, G, g, {"h": hessian, "g": gradient, "a": a, "lba": lba, "uba": uba, "lbx": lbw[ns:] - w[ns:],
                     "ubx": ubw[ns:] - w[ns:]}


def qp_solver(qp: str, args: dict[str, ca.MX]) -> ca.Function:
    """The ``qp`` conic plugin for the condensed QP of ``condensed_qp``'s arguments (dense), raising on failure."""
    quiet = {"qrqp": {"print_iter": False, "print_header": False, "print_info": False},
             "qpoases": {"printLevel": "none"}, "osqp": {"osqp": {"verbose": False}}}
    return ca.conic("nmpc_qp", qp, {"h": ca.Sparsity.dense(*args["h"].shape), "a": ca.Sparsity.dense(*args["a"].shape)},
                    {**quiet.get(qp, {}), "error_on_fail": True})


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


class QpFailure(RuntimeError):
    """The QP of an SQP iteration failed (the plugin said so, or its solution breaks a bound)."""


class InPlaceCall:
    """A CasADi function evaluated on preallocated NumPy arrays through ``Function.buffer``: a plain
    call converts every NumPy argument to a DM, which would cost as much as the iteration itself. The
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

    def again(self, first: np.ndarray) -> list[np.ndarray]:
        """The last call once more with only its first argument changed (an SQP iteration's next w)."""
        self.inputs[0][:] = first
        self._evaluate()
        return self.outputs

