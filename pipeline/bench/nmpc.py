"""bench=nmpc: the NMPC's control cycle on recorded problems (targets on a 2-core AVX2 machine: median
≤ 1 ms, p99 ≤ 2× the median, ≥ 25× faster than the model in CasADi's VM, plans bit-identical across
``-march`` targets).

Problems are recorded from a closed loop of the fast path (compiled model, the configured
``controller.solver.rti_iterations`` SQP iterations with their line search per cycle) on
``stairs_up`` with the trained model (model store). Then, on the same observations and controller
states (warm starts), per backend:
- ``rti_compiled``: the fast path, a full cycle (references, feedforward, solve, post-processing),
  and where its time goes (``cycle_split``: model, plan maps, QP, glue);
- ``rti_casadi``: the same cycle with the model linearised in CasADi's virtual machine;
- ``sqp_converged``: the same SQP (line search on the ℓ1 merit) iterated until max |Δw| ≤
  ``bench.converged_tol``, with ``bench.converged_halvings`` (full Gauss–Newton steps cycle here);
- ``ipopt``: the same NLP (multiple shooting, the model as CasADi MX, limited-memory Hessian),
  the naive reference, on every ``bench.ipopt_every``-th problem (it takes seconds a solve);
- ``rti_l4casadi``: the same cycle with the model through L4CasADi, the paper's path, when that
  optional package is installed (reported as not installed otherwise);
- ``rti_x86-64-v3``: the fast path compiled for AVX2 + FMA instead of this CPU, its plans compared
  bit for bit with the native build's (the generated C gives the same bits on every target).
Costs are the objective (eq. 7a) of each backend's input plan with its states rolled out through
f_θ, so a plan whose dynamics gaps are still open is scored by what it would really do. The cost
gap of the fast path against the converged SQP is reported per problem (open loop) and over whole
episodes, fast path and converged SQP each closing the loop (``bench.closed_loop``: terrains ×
repeats, the closed-loop cost: the realised stage costs summed over each episode, with a paired
bootstrap interval — on one seed the two controllers' episode costs can differ severalfold (contact
makes episodes chaotic), hence many episodes and the interval).
Finally the fast path's cycle time for hidden widths 64/128/256 (random weights: timing only).
"""

import copy
import importlib.util
import time
from dataclasses import replace
from pathlib import Path

import casadi as ca
import numpy as np
import torch
from omegaconf import DictConfig

from pipeline.control import compiled_model
from pipeline.control.model import learned_model, model_functions
from pipeline.control.nmpc import NeuralMpc, neural_mpc
from pipeline.control.ocp import stacked_references
from pipeline.control.specs import NmpcSpec
from pipeline.control.sqp import InPlaceCall, condensed_qp, qp_solver
from pipeline.kinematics.features import absolute_history, n_inputs
from pipeline.kinematics.model import ResidualMLP, export
from pipeline.kinematics.weights import ModelStore
from pipeline.metrics.statistics import interval, resample_indices
from pipeline.progress import Progress, progress_iter
from pipeline.sim.episode import Episode, Observation
from pipeline.sim.loop import drive
from pipeline.sim.specs import TerrainSpec
from pipeline.sim.terrain import build_terrain

Row = tuple[str, float | int | str, str]
Problem = tuple[Observation, tuple]


def fast_path(cfg: DictConfig, weights: Path, backend: str = "compiled", **solver: float | bool) -> NeuralMpc:
    """The configured NMPC (``nmpc.neural_mpc``) on ``weights``, with the model backend and solver options
    (``SolverOptions`` fields) replaced."""
    spec = NmpcSpec.from_config(cfg)
    return neural_mpc(replace(spec, solver=replace(spec.solver, model=backend, **solver)), weights)


def closed_loop(cfg: DictConfig, mpc: NeuralMpc, terrain_cfg: DictConfig, seed: int, cycles: int,
                desc: str) -> tuple[list[Problem], np.ndarray, bool]:
    """Run at most ``cycles`` cycles: the (observation, controller state) before each, the realised
    stage costs ‖s_{t+1} − s_ref,1(t)‖²_W + ‖u_t − u_ff,0(t)‖²_R with cycle t's references, success."""
    problems, references, costs = [], [], []

    def recorded(obs: Observation) -> np.ndarray:
        problems.append((obs, copy.deepcopy((mpc.u_prev, mpc.plan, mpc.predicted))))
        references.append(mpc.references(obs))
        return mpc(obs)

    def stage_cost(_: Observation, u: np.ndarray, nxt: Observation) -> None:
        (s_ref, u_ff), p = references[-1], mpc.params
        costs.append(float(np.sum(p.W * (nxt.state - s_ref[1]) ** 2) + np.sum(p.R * (u - u_ff[0]) ** 2)))
        bar.update()

    terrain = build_terrain(TerrainSpec.from_config(terrain_cfg), float(cfg.sim.sensing.d_m))
    with Episode.from_config(cfg, terrain, seed) as ep, \
            Progress(cycles, desc, "cycle") as bar:
        drive(ep, recorded, ep.reset(), stage_cost, max_steps=cycles)
        return problems, np.array(costs), ep.success


def closed_loop_comparison(cfg: DictConfig, weights: Path, converged_solver: dict) -> tuple[dict, list[Row]]:
    """Whole episodes, fast path against converged SQP, on every terrain × repeat of ``bench.closed_loop``:
    the closed-loop cost J = Σ_t stage cost over the episode (ended by success, failure or
    ``max_cycles``). A sum, not a mean per cycle: a robot stalled in front of a step pays little a
    cycle but for many cycles. Contact makes single episodes chaotic: compare the totals."""
    from hydra import compose

    spec = cfg.bench.closed_loop
    totals: dict[str, list[float]] = {"rti": [], "converged": []}
    successes = dict.fromkeys(totals, 0)
    rows, metrics = [], {}
    for name in spec.terrains:
        terrain_cfg = compose("config", overrides=[f"terrain={name}"]).terrain
        for repeat in range(int(spec.repeats)):
            seed, summary = int(cfg.seed) + repeat, []
            for label, solver in (("rti", {}), ("converged", converged_solver)):
                mpc = fast_path(cfg, weights, **solver)
                _, costs, success = closed_loop(cfg, mpc, terrain_cfg, seed, int(spec.max_cycles),
                                                f"{name} seed {seed}, {label}")
                totals[label].append(float(costs.sum()))
                successes[label] += bool(success)
                metrics[f"closed_loop_{label}_{name}_{repeat}_cost"] = float(costs.sum())
                metrics[f"closed_loop_{label}_{name}_{repeat}_success"] = bool(success)
                metrics[f"closed_loop_{label}_{name}_{repeat}_cycles"] = len(costs)
                summary.append(f"{costs.sum():.1f} ({len(costs)} cycles{'' if success else ', failed'})")
            rows.append((f"closed loop {name}, seed {seed}: J rti / converged", " / ".join(summary), ""))
    metrics.update({f"closed_loop_{label}_successes": n for label, n in successes.items()})
    fast, conv = np.array(totals["rti"]), np.array(totals["converged"])
    metrics["closed_loop_cost_gap"] = float(fast.sum() / conv.sum() - 1)
    # 90 % bootstrap interval: episodes resampled in pairs (same terrain and seed for both controllers)
    draws = resample_indices(np.zeros(len(fast)), 4000, int(cfg.seed))
    low, high = interval(fast[draws].sum(1) / conv[draws].sum(1) - 1)
    metrics["closed_loop_cost_gap_low"], metrics["closed_loop_cost_gap_high"] = float(low), float(high)
    rows.append(("closed-loop cost gap, rti vs converged SQP (Σ J over episodes) [90 % interval]",
                 f"{100 * metrics['closed_loop_cost_gap']:.2f} [{100 * low:.1f}, {100 * high:.1f}]", "% (target ≤ 1)"))
    rows.append(("episodes succeeded, rti / converged",
                 f"{metrics['closed_loop_rti_successes']} / {metrics['closed_loop_converged_successes']}",
                 f"of {len(totals['rti'])}"))
    return metrics, rows


def restore(mpc: NeuralMpc, state: tuple) -> None:
    u_prev, plan, predicted = state
    mpc.u_prev = u_prev.copy()
    mpc.plan = None if plan is None else plan.copy()
    mpc.predicted = None if predicted is None else predicted.copy()


def plan_cost(mpc: NeuralMpc, obs: Observation, s_ref: np.ndarray, u_ff: np.ndarray, U: np.ndarray) -> float:
    """Eq. 7a for the input plan U, its states rolled out through f_θ with the buffer recursion."""
    history_abs = absolute_history(obs.history[None], obs.state[None])[0]
    S = mpc.problem.rollout(U, obs.state, history_abs, obs.height_sequence)
    weights, _, _ = mpc.solver_vectors()
    w = np.concatenate([S.ravel(), U.ravel()])
    return float(np.sum(weights * (w - stacked_references(s_ref, u_ff)) ** 2))


def replay(mpc: NeuralMpc, problems: list[Problem], desc: str) -> tuple[np.ndarray, np.ndarray]:
    """Cycle times (ms) and plan costs of ``mpc`` on the recorded problems, each from its own state."""
    times, costs = [], []
    for obs, state in progress_iter(problems, desc, "problem"):
        restore(mpc, state)
        s_ref, u_ff = mpc.references(obs)
        t0 = time.perf_counter()
        mpc(obs)
        times.append((time.perf_counter() - t0) * 1e3)
        ok = mpc.stats.status[-1] == "success"
        costs.append(plan_cost(mpc, obs, s_ref, u_ff, mpc.plan) if ok else np.nan)
    return np.array(times), np.array(costs)


def cycle_split(mpc: NeuralMpc, weights: Path, problems: list[Problem], cycle_ms: np.ndarray) -> tuple[dict, list[Row]]:
    """Where a fast-path cycle's time goes. Each cycle is re-run iteration by iteration, and every part
    it calls is timed alone on that iteration's inputs: the model (the linearisation at the iterate,
    a forward pass per line-search trial), the plan maps (stage inputs per model call, condensing) and
    the QP (the conic alone on the iteration's condensed QP). Per cycle the parts' sums; the glue
    (Python, CasADi's VM between the parts) is the measured cycle less them; medians over the problems.
    Parts timed alone run in a warm cache, so they are a lower bound and the glue an upper one."""
    spec, problem, H = mpc.spec, mpc.problem, mpc.H
    model = model_functions(spec.model(weights))
    plan = compiled_model.plan_functions(problem.T, problem.L, problem.plan_sources, spec.solver.build_dir,
                                         spec.solver.march)
    (linearisation, forward), (stage_inputs, condensing) = ([InPlaceCall(f) for f in fs] for fs in (model, plan))
    symbols = [ca.MX.sym(n, k) for n, k in (("w", problem.n_w), ("m", problem.L.shape[1]), ("w_ref", problem.n_w),
                                              ("weights", problem.n_w), ("lbw", problem.n_w), ("ubw", problem.n_w))]
    rate = [ca.MX.sym("rate", 6)] if spec.plan_rate_limit else []
    *_, qp_args = condensed_qp(problem, model[0], plan, spec.state_bounds.bounded, *symbols, *rate)
    symbols += rate
    qp_inputs = InPlaceCall(ca.Function("qp_inputs", symbols, list(qp_args.values())))
    qp = qp_solver(spec.solver.qp, qp_args)
    conic, slots = InPlaceCall(qp), [qp.name_in().index(name) for name in qp_args]

    def timed(call: InPlaceCall, *args: np.ndarray) -> float:
        t0 = time.perf_counter()
        call(*args)
        return 1e3 * (time.perf_counter() - t0)

    parts: dict[str, list[float]] = {"model": [], "plan maps": [], "QP": []}
    for obs, state in problems:
        restore(mpc, state)
        s_ref, u_ff = mpc.references(obs)
        history_abs = absolute_history(obs.history[None], obs.state[None])[0]
        args = (obs.state, history_abs, obs.height_sequence)
        cost_weights, lbw, ubw = mpc.solver_vectors()
        w_ref, m = stacked_references(s_ref, u_ff), problem.measurement(*args)
        w = np.clip(mpc.warm_start(*args), lbw, ubw)
        cycle = dict.fromkeys(parts, 0.0)
        for i in range(mpc.rti_iterations):
            t_inputs = timed(stage_inputs, w, m)
            X = stage_inputs.outputs[0].copy()
            forward(X + (1.0 if i == 0 else 0.0))  # the kept pass as the cycle finds it: another X's at the warm
            cycle["model"] += timed(linearisation, X)  # start, then the accepted trial's (the reverse pass alone)
            cycle["plan maps"] += t_inputs + timed(condensing, linearisation.outputs[1], np.zeros(5 * H),
                                                   cost_weights[: 5 * H])
            values = [np.zeros(qp.nnz_in(j)) for j in range(qp.n_in())]
            for slot, value in zip(slots, qp_inputs(w, m, w_ref, cost_weights, lbw, ubw, *mpc.rate_arguments()),
                                   strict=True):
                values[slot] = value.copy()
            cycle["QP"] += timed(conic, *values)
            w_next, _, alpha = mpc.iteration(w, m, w_ref, cost_weights, lbw, ubw, mpc.merit_penalty,
                                             *mpc.rate_arguments())
            trials = min(round(-np.log2(alpha[0])) + 1, mpc.spec.solver.halvings)  # the last step is not tried
            cycle["model"] += trials * timed(forward, X + 1e-9)
            cycle["plan maps"] += trials * t_inputs
            w = w_next.copy()
        for name, value in cycle.items():
            parts[name].append(value)
    medians = {name: float(np.median(v)) for name, v in parts.items()}
    glue = float(np.median(cycle_ms)) - sum(medians.values())
    metrics = {f"wall_split_{name.replace(' ', '_').lower()}_ms": v for name, v in medians.items()}
    metrics["wall_split_glue_ms"] = glue
    rows = [(f"rti_compiled split: {name} (median per cycle, timed alone)", f"{v:.3f}", "ms")
            for name, v in medians.items()]
    rows.append(("rti_compiled split: glue (the cycle's median less the parts)", f"{glue:.3f}", "ms"))
    return metrics, rows


def identical_plans(a: NeuralMpc, b: NeuralMpc, problems: list[Problem]) -> int:
    """On how many recorded problems two builds of the controller plan the same bits."""
    same = 0
    for obs, state in problems:
        plans = []
        for mpc in (a, b):
            restore(mpc, state)
            mpc(obs)
            plans.append(None if mpc.plan is None else mpc.plan.copy())
        same += plans[0] is not None and plans[1] is not None and np.array_equal(plans[0], plans[1])
    return same


def ipopt_solver(mpc: NeuralMpc) -> ca.Function:
    """The naive reference: the same multiple-shooting NLP handed to ipopt as it stands."""
    problem, H = mpc.problem, mpc.H
    w, m = ca.MX.sym("w", problem.n_w), ca.MX.sym("m", problem.L.shape[1])
    w_ref, weights = ca.MX.sym("w_ref", problem.n_w), ca.MX.sym("weights", problem.n_w)
    S = ca.reshape(w[: 5 * H], 5, H)
    gaps = ca.vec(S - ca.horzcat(m[:5], S[:, :-1]) - problem.f.map(H)(problem.stage_input_matrix(w, m)))
    nlp = {"x": w, "p": ca.vertcat(m, w_ref, weights), "f": ca.sum1(weights * (w - w_ref) ** 2), "g": gaps}
    return ca.nlpsol("ipopt_reference", "ipopt", nlp, {
        "print_time": False, "ipopt": {"print_level": 0, "hessian_approximation": "limited-memory",
                                       "tol": 1e-8, "max_iter": 500, "sb": "yes"}})


def run_ipopt(mpc: NeuralMpc, problems: list[Problem], every: int) -> tuple[np.ndarray, np.ndarray]:
    solver = ipopt_solver(mpc)
    times, costs = [], []
    for obs, state in progress_iter(problems[::every], "ipopt", "problem"):
        restore(mpc, state)
        s_ref, u_ff = mpc.references(obs)
        history_abs = absolute_history(obs.history[None], obs.state[None])[0]
        args = (obs.state, history_abs, obs.height_sequence)
        weights, lbw, ubw = mpc.solver_vectors()
        p = np.concatenate([mpc.problem.measurement(*args), stacked_references(s_ref, u_ff), weights])
        t0 = time.perf_counter()
        sol = solver(x0=np.clip(mpc.warm_start(*args), lbw, ubw), p=p, lbx=lbw, ubx=ubw, lbg=0, ubg=0)
        times.append((time.perf_counter() - t0) * 1e3)
        ok = solver.stats()["success"]
        U = np.asarray(sol["x"]).ravel()[5 * mpc.H:].reshape(mpc.H, 3)
        costs.append(plan_cost(mpc, obs, s_ref, u_ff, U) if ok else np.nan)
    return np.array(times), np.array(costs)


def gap(costs: np.ndarray, reference: np.ndarray) -> np.ndarray:
    ok = np.isfinite(costs) & np.isfinite(reference) & (reference > 0)
    return (costs[ok] - reference[ok]) / reference[ok]


def timing(metrics: dict, rows: list[Row], name: str, label: str, times: np.ndarray, unit: str = "ms") -> None:
    metrics[f"wall_{name}_ms_median"] = float(np.median(times))
    metrics[f"wall_{name}_ms_p99"] = float(np.percentile(times, 99))
    rows.append((f"{label} (median / p99)", f"{np.median(times):.3f} / {np.percentile(times, 99):.3f}", unit))


def run(cfg: DictConfig, out_dir: Path) -> tuple[dict[str, float | int | bool], list[Row]]:
    torch.set_num_threads(1)
    b = cfg.bench
    weights = ModelStore.from_config(cfg).weights
    _, _, meta = learned_model(weights)
    mpc = fast_path(cfg, weights)
    problems, _, _ = closed_loop(cfg, mpc, cfg.terrain, int(cfg.seed), int(b.cycles), "record problems")
    converged_solver = {"rti_iterations": int(b.converged_iterations), "step_tol": float(b.converged_tol),
                        "halvings": int(b.converged_halvings)}
    converged = fast_path(cfg, weights, **converged_solver)

    metrics: dict[str, float | int | bool] = {"problems": len(problems), "hidden": int(meta["hidden"])}
    rows: list[Row] = [("recorded problems", len(problems), "")]
    rti_ms, rti_cost = replay(mpc, problems, "rti_compiled")
    metrics["wall_cycle_ms_median"], metrics["wall_cycle_ms_p99"] = float(np.median(rti_ms)), \
        float(np.percentile(rti_ms, 99))
    metrics["rti_failures"] = int(np.sum(~np.isfinite(rti_cost)))
    rows.append((f"rti_compiled: full cycle, hidden {meta['hidden']} (median / p99)",
                 f"{np.median(rti_ms):.3f} / {np.percentile(rti_ms, 99):.3f}", "ms (target ≤ 1 / ≤ 2× median)"))
    split_metrics, split_rows = cycle_split(mpc, weights, problems, rti_ms)
    metrics.update(split_metrics)
    rows += split_rows
    portable = fast_path(cfg, weights, march="x86-64-v3")
    v3_ms, _ = replay(portable, problems, "rti_x86-64-v3")
    timing(metrics, rows, "cycle_x86_64_v3", "rti_x86-64-v3: full cycle, built for AVX2 + FMA", v3_ms)
    metrics["x86_64_v3_identical_plans"] = identical_plans(mpc, portable, problems)
    rows.append(("rti_x86-64-v3: plans bit-identical to the native build's",
                 f"{metrics['x86_64_v3_identical_plans']} / {len(problems)}", "problems"))
    vm_ms, _ = replay(fast_path(cfg, weights, "casadi"), problems, "rti_casadi")
    timing(metrics, rows, "cycle_casadi", "rti_casadi: full cycle, model in CasADi's VM", vm_ms)
    metrics["fast_path_speedup"] = float(np.median(vm_ms) / np.median(rti_ms))
    rows.append(("rti_compiled against rti_casadi (median cycle)", f"{metrics['fast_path_speedup']:.1f}",
                 "× faster (target ≥ 25)"))
    conv_ms, conv_cost = replay(converged, problems, "sqp_converged")
    timing(metrics, rows, "cycle_converged", "sqp_converged: full cycle", conv_ms)
    metrics["converged_failures"] = int(np.sum(~np.isfinite(conv_cost)))
    ip_ms, ip_cost = run_ipopt(mpc, problems, int(b.ipopt_every))
    timing(metrics, rows, "solve_ipopt", f"ipopt (every {b.ipopt_every}th problem): solve", ip_ms)
    if importlib.util.find_spec("l4casadi") is not None:
        l4_ms, _ = replay(fast_path(cfg, weights, "l4casadi"), problems, "rti_l4casadi")
        timing(metrics, rows, "cycle_l4casadi", "rti_l4casadi: full cycle, model through L4CasADi", l4_ms)
    else:
        rows.append(("rti_l4casadi", "not installed (optional)", ""))

    open_gap, ip_gap = gap(rti_cost, conv_cost), gap(ip_cost, conv_cost[:: int(b.ipopt_every)])
    metrics.update({"rti_cost_gap_mean": float(open_gap.mean()), "rti_cost_gap_median": float(np.median(open_gap)),
                    "rti_cost_gap_p95": float(np.percentile(open_gap, 95)),
                    "ipopt_vs_converged_gap_median": float(np.median(ip_gap)) if len(ip_gap) else float("nan"),
                    "ipopt_failures": int(np.sum(~np.isfinite(ip_cost)))})
    spread = [100 * np.median(open_gap), 100 * open_gap.mean(), 100 * np.percentile(open_gap, 95)]
    rows += [("open-loop plan cost gap, rti vs converged SQP (median / mean / p95)",
              " / ".join(f"{v:.1f}" for v in spread), "%"),
             ("ipopt vs converged SQP plan cost (median)",
              f"{100 * metrics['ipopt_vs_converged_gap_median']:.2f}", "%")]
    loop_metrics, loop_rows = closed_loop_comparison(cfg, weights, converged_solver)
    metrics.update(loop_metrics)
    rows += loop_rows

    n_in = n_inputs(int(cfg.sim.sensing.n_m), int(cfg.sim.sensing.history))
    for width in b.widths:
        model = ResidualMLP(n_in, int(width), int(meta["blocks"]))
        rng = np.random.default_rng(0)
        model.set_normalisation(rng.normal(size=(64, n_in)), rng.normal(size=(64, 5)) * 0.02)
        export(model, {**meta, "hidden": int(width)}, out_dir / f"width_{width}")
        times, _ = replay(fast_path(cfg, out_dir / f"width_{width}" / "weights.npz"), problems, f"width {width}")
        timing(metrics, rows, f"cycle_hidden{width}", f"rti_compiled: full cycle, random hidden {width}", times)
    return metrics, rows
