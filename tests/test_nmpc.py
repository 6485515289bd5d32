"""Constrained neural MPC: tracking and bounds, run-time λ, buffer recursion, the compiled model,
fallback, closed loop."""

import sys
from pathlib import Path

import casadi as ca
import numpy as np
import pytest
import torch

from pipeline.control import compiled_model
from pipeline.control.model import analytic_model, learned_model, model_functions, vm_linearisation
from pipeline.control.nmpc import NeuralMpc
from pipeline.control.ocp import Problem
from pipeline.control.specs import NmpcSpec
from pipeline.control.sqp import l1_merit, sqp_iteration
from pipeline.errors import ConfigError, InputError
from pipeline.kinematics.features import absolute_history, make_inputs, n_inputs, plan_columns, push_history
from pipeline.kinematics.flippers import FlipperKinematics
from pipeline.kinematics.model import ResidualMLP, export, load_checkpoint
from pipeline.params import NmpcParams
from pipeline.sim.episode import Episode
from pipeline.sim.loop import drive
from pipeline.sim.specs import TerrainSpec
from pipeline.sim.terrain import build_terrain
from tests.test_sim import D_M, config


def run_closed_loop(cfg, mpc: NeuralMpc, steps: int | None = None):
    commands = []
    with Episode.from_config(cfg, build_terrain(TerrainSpec.from_config(cfg.terrain), D_M), 0) as ep:
        drive(ep, mpc, ep.reset(), lambda _, u, __: commands.append(u), max_steps=steps)
        return ep, np.array(commands), ep.log.arrays()


def test_tracks_the_speed_reference_within_every_bound() -> None:
    cfg = config("controller=nmpc_fixed", "terrain=flat")
    mpc = NeuralMpc(NmpcSpec.from_config(cfg), analytic_model(32, 4, 0.1))
    ep, u, _ = run_closed_loop(cfg, mpc)
    assert ep.success and mpc.stats.failures == 0
    p = mpc.params
    assert np.all(u[:, 0] >= p.v_min - 1e-9) and np.all(u[:, 0] <= p.v_max + 1e-9)
    assert np.all(np.abs(u[:, 1:]) <= cfg.robot.limits.flipper_rate + 1e-9)
    assert np.all(np.abs(np.diff(u, axis=0)) <= p.du_max + 1e-9)  # the rate limit holds on the applied input
    assert np.mean(u[len(u) // 2:, 0]) == pytest.approx(p.v_ref, abs=0.02)  # the ramp reaches v_ref
    assert np.all(mpc.predicted[:, 2:] >= mpc.s_lb[2:] - 1e-6) and np.all(mpc.predicted[:, 2:] <= mpc.s_ub[2:] + 1e-6)


def test_the_ramp_starts_at_the_measured_speed_and_du_max_limits_the_speed_alone() -> None:
    """Eq. 14's v_0 is the measured speed (floored at ``controller.v0``); Table III's Δu_max
    rate-limits the speed channel, the flippers keep their own limit."""
    from dataclasses import replace

    cfg = config("controller=nmpc_fixed", "terrain=flat", "controller.params.du_max=0.05")
    mpc = NeuralMpc(NmpcSpec.from_config(cfg), analytic_model(32, 4, 0.1))
    with Episode.from_config(cfg, build_terrain(TerrainSpec.from_config(cfg.terrain), D_M), 0) as ep:
        obs = ep.reset()
    dt, v_ref, H = mpc.dt, mpc.params.v_ref, mpc.H
    for measured, start in ((0.33, 0.33), (0.0, cfg.controller.v0)):
        rates = obs.rates.copy()
        rates[0] = measured
        s_ref, _ = mpc.references(replace(obs, rates=rates))
        assert np.diff(s_ref[:, 0])[0] / dt == pytest.approx(start + (v_ref - start) / H)
    alpha, flipper = mpc.params.alpha_sm, cfg.controller.flipper_du_max
    u = mpc.rate_limited(np.array([0.5, 1.0, -1.0]), np.zeros(3))
    assert u == pytest.approx([alpha * 0.05, alpha * flipper, -alpha * flipper])


def test_a_lambda_change_takes_effect_without_a_rebuild() -> None:
    """The ramp's floor below the edited v_ref: the tuned floor (0.30) holds a lower v_ref's ramp at min(v0, v_max)."""
    cfg = config("controller=nmpc_fixed", "terrain=flat", "controller.v0=0.12")
    mpc = NeuralMpc(NmpcSpec.from_config(cfg), analytic_model(32, 4, 0.1))
    built = (mpc.problem, mpc.iteration)
    run_closed_loop(cfg, mpc, steps=30)
    fast = mpc.plan[-1, 0]
    mpc.set_params(mpc.params.edited(v_ref=0.15, v_max=0.2))
    _, u, _ = run_closed_loop(cfg, mpc, steps=30)
    assert (mpc.problem, mpc.iteration) == built
    assert fast == pytest.approx(0.30, abs=0.03) and u[-1, 0] == pytest.approx(0.15, abs=0.02)
    assert u[:, 0].max() <= 0.2 + 1e-9


@pytest.fixture(scope="module")
def random_model(tmp_path_factory):
    torch.manual_seed(0)
    model = ResidualMLP(n_inputs(32, 4), 32, 2)
    rng = np.random.default_rng(0)
    model.set_normalisation(rng.normal(size=(50, n_inputs(32, 4))), rng.normal(size=(50, 5)) * 0.05)
    out = tmp_path_factory.mktemp("model")
    export(model, {"n_in": n_inputs(32, 4), "n_m": 32, "k": 4, "hidden": 32, "blocks": 2}, out)
    return model, out / "weights.npz"


def test_buffer_recursion_matches_a_hand_unrolled_prediction(random_model) -> None:
    model, weights = random_model
    f, jac, _ = learned_model(weights)
    problem = Problem.build(f, 12, 32, 4)
    lin = vm_linearisation(f, jac, 12, problem.columns)
    rng = np.random.default_rng(1)
    s0 = np.array([0.5, 0.12, 0.1, 0.2, -0.1])
    hist = absolute_history(rng.normal(size=(1, 4, 8)) * 0.05, s0[None])[0]
    heights, U = rng.normal(size=65) * 0.05, rng.normal(size=(12, 3)) * 0.3
    S = problem.rollout(U, s0, hist, heights)
    # by hand: the evaluation code's recursion with the torch model
    state, h = s0[None].copy(), hist[None].copy()
    for j in range(12):
        state = state + model.predict(make_inputs(heights[None], s0[None, :2], h, U[j][None]))
        h = push_history(h, state, U[j][None])
        np.testing.assert_allclose(S[j], state[0], rtol=1e-4, atol=1e-6)
    # the stage inputs, symbolic (T w + L m, the solver's) and in NumPy, agree
    m = problem.measurement(s0, hist, heights)
    w = np.concatenate([S.ravel(), U.ravel()])
    X = ca.Function("X", [wx := ca.MX.sym("w", 96), mx := ca.MX.sym("m", len(m))],
                    [problem.stage_input_matrix(wx, mx)])
    np.testing.assert_allclose(np.asarray(X(w, m)).T, problem.stage_inputs(w, s0, hist, heights), atol=1e-12)
    condensing, weights = problem.condensing(), rng.uniform(0.5, 2, size=60)

    def condensed(w):
        F, J = lin(np.asarray(X(w, m)))
        d = ca.Function("d", [wx, mx], [problem.gap_vector(wx, mx, ca.DM(F))])(w, m)
        return [np.asarray(v) for v in (d, *condensing(J, d, weights))]

    d, G, g, Hs = condensed(w)
    np.testing.assert_allclose(d, 0.0, atol=1e-9)  # a rollout closes every gap
    np.testing.assert_allclose(Hs, G.T @ (weights[:, None] * G), rtol=1e-12)
    # the condensed dynamics: G = ∂ŝ/∂U along the rollout, against central finite differences
    eps = 1e-6
    for i in rng.choice(36, 12, replace=False):
        e = np.zeros(36)
        e[i] = eps
        fd = problem.rollout((U.ravel() + e).reshape(12, 3), s0, hist, heights) - \
            problem.rollout((U.ravel() - e).reshape(12, 3), s0, hist, heights)
        np.testing.assert_allclose(G[:, i], fd.ravel() / (2 * eps), atol=1e-6)
    # and g closes the linearised gaps of perturbed states: the rollout's states to second order
    S_off = S + rng.normal(size=S.shape) * 1e-4
    _, _, g, _ = condensed(np.concatenate([S_off.ravel(), U.ravel()]))
    np.testing.assert_allclose(g.ravel(), (S - S_off).ravel(), atol=1e-7)


def test_the_compiled_model_matches_casadi(random_model, tmp_path, monkeypatch) -> None:
    """The generated C (the fast path) against CasADi's VM: values, Jacobian blocks, saturated tanh, NaN."""
    _, weights = random_model
    f, jac, _ = learned_model(weights)
    columns = Problem.build(f, 12, 32, 4).columns
    compiled, forward = compiled_model.build(weights, 12, columns, tmp_path)
    reference = vm_linearisation(f, jac, 12, columns)
    rng = np.random.default_rng(2)
    for scale in (0.1, 1.0, 100.0):  # 100: deep in tanh's saturation
        X = rng.normal(size=(n_inputs(32, 4), 12)) * scale
        (F, J), (F_ref, J_ref) = compiled(X), reference(X)
        assert J.sparsity() == J_ref.sparsity()
        np.testing.assert_allclose(np.asarray(F), np.asarray(F_ref), rtol=1e-6, atol=1e-9)
        np.testing.assert_array_equal(np.asarray(forward(X)), np.asarray(F))
        forward(X + 1.0)  # the kept forward pass belongs to another X now: X's is recomputed, not reused
        F_again, J_again = compiled(X)
        np.testing.assert_array_equal(np.asarray(F_again), np.asarray(F))
        np.testing.assert_array_equal(np.asarray(J_again.nonzeros()), np.asarray(J.nonzeros()))
        J, J_ref = np.asarray(ca.densify(J)), np.asarray(ca.densify(J_ref))  # J in single precision
        np.testing.assert_allclose(J, J_ref, rtol=1e-5, atol=1e-6 * np.abs(J_ref).max())
    X[70, 3] = np.nan
    F, _ = compiled(X)
    assert np.isnan(np.asarray(F)[:, 3]).all() and np.isfinite(np.delete(np.asarray(F), 3, axis=1)).all()
    # the problem's maps as C: stage inputs and condensing against the VM twins
    problem = Problem.build(f, 12, 32, 4)
    stage_inputs, condensing = compiled_model.plan_functions(problem.T, problem.L, problem.plan_sources, tmp_path)
    w, m = rng.normal(size=96), rng.normal(size=problem.L.shape[1])
    np.testing.assert_array_equal(np.asarray(stage_inputs(w, m)), np.asarray(problem.stage_input_function()(w, m)))
    J, d, Ws = compiled(np.asarray(stage_inputs(w, m)))[1], rng.normal(size=60), rng.uniform(0.5, 2, size=60)
    for got, want in zip(condensing(J, d, Ws), problem.condensing()(J, d, Ws), strict=True):
        np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-12, atol=1e-12)
    with pytest.raises(InputError, match="T must select one entry of w"):
        compiled_model.plan_functions(2 * problem.T, problem.L, problem.plan_sources, tmp_path)
    assert compiled_model.build(weights, 12, columns, tmp_path)[0].name() == "f_theta_lin"  # built once, loaded again
    assert len(list(tmp_path.glob("f_theta_lin_*.so"))) == 1
    monkeypatch.setenv("CC", "no-such-compiler")
    with pytest.raises(InputError, match="no C compiler 'no-such-compiler'"):
        compiled_model.build(weights, 11, columns, tmp_path)


def test_the_line_search_takes_the_first_step_that_lowers_the_merit() -> None:
    """The in-graph switch against the merit evaluated by hand at α = 1, ½, …: the first α whose merit is
    below the merit at w, else the shortest. A saturating model (0.3 tanh(A x)) makes full steps fail."""
    rng = np.random.default_rng(3)
    x = ca.MX.sym("x", n_inputs(32, 4))
    f = ca.Function("f", [x], [0.3 * ca.tanh(ca.mtimes(ca.DM(rng.normal(size=(5, x.numel())) * 2), x))])
    problem = Problem.build(f, 12, 32, 4)
    model = vm_linearisation(f, ca.Function("J", [x], [ca.jacobian(f(x), x)]), 12, problem.columns), f.map(12)
    plan = problem.stage_input_function(), problem.condensing()
    full, searched = (sqp_iteration(problem, *model, plan, "daqp", h) for h in (0, 4))
    merit = l1_merit(problem, plan[0], model[1])
    gaps = ca.Function("gaps", [wx := ca.MX.sym("w", 96), mx := ca.MX.sym("m", problem.L.shape[1])],
                       [problem.gap_vector(wx, mx, model[1](problem.stage_input_matrix(wx, mx)))])
    box = np.concatenate([np.full(60, 10.0), np.full(36, 1.0)])
    chosen = []
    for _ in range(20):
        s0 = np.array([0.0, 0.1, 0.0, 0.0, 0.0])
        m = problem.measurement(s0, absolute_history(rng.normal(size=(1, 4, 8)) * 0.1, s0[None])[0],
                                rng.normal(size=65) * 0.1)
        w, w_ref = rng.normal(size=96) * 0.3, rng.normal(size=96) * 0.3
        args = (m, w_ref, np.ones(96), -box, box, 1.0)
        step = full(w, *args)[0].toarray(True) - w
        w_next, _, alpha = searched(w, *args)
        at_w = float(np.sum((w - w_ref) ** 2) + np.abs(np.asarray(gaps(w, m))).sum())
        trials = [float(merit(w + a * step, m, w_ref, np.ones(96), 1.0)) for a in 2.0 ** -np.arange(5)]
        expected = next((a for a, v in zip(2.0 ** -np.arange(5), trials, strict=True) if v < at_w), 2.0 ** -4)
        assert float(alpha) == expected
        np.testing.assert_allclose(w_next.toarray(True), w + expected * step, atol=1e-12)
        chosen.append(expected)
    assert min(chosen) < 1 and max(chosen) == 1  # both branches were taken


def test_the_l4casadi_backend_without_the_package_is_a_clear_error(random_model, tmp_path, monkeypatch) -> None:
    _, weights = random_model
    spec = NmpcSpec.from_config(config("controller=nmpc_fixed", "controller.solver.model=l4casadi",
                                       f"controller.solver.build_dir={tmp_path}"))
    monkeypatch.setitem(sys.modules, "l4casadi", None)  # import l4casadi raises ImportError
    with pytest.raises(ConfigError, match="l4casadi package is not installed"):
        model_functions(spec.model(weights))


def test_the_l4casadi_backend_matches_casadi(random_model, tmp_path) -> None:
    """The optional paper path (skipped where the optional package is not installed, as in CI)."""
    pytest.importorskip("l4casadi")
    _, weights = random_model
    spec = NmpcSpec.from_config(config("controller=nmpc_fixed", "controller.solver.model=l4casadi",
                                       f"controller.solver.build_dir={tmp_path}"))
    f, jac, _ = learned_model(weights)
    (lin, forward), reference = model_functions(spec.model(weights)), vm_linearisation(f, jac, 12, plan_columns(32, 4))
    X = np.random.default_rng(4).normal(size=(n_inputs(32, 4), 12))
    np.testing.assert_allclose(np.asarray(forward(X)), np.asarray(reference(X)[0]), atol=1e-6)
    np.testing.assert_allclose(np.asarray(ca.densify(lin(X)[1])), np.asarray(ca.densify(reference(X)[1])), atol=1e-6)


def test_an_injected_solver_failure_takes_the_fallback_path() -> None:
    cfg = config("controller=nmpc_fixed", "terrain=flat")
    mpc = NeuralMpc(NmpcSpec.from_config(cfg), analytic_model(32, 4, 0.1))
    run_closed_loop(cfg, mpc, steps=20)
    plan = mpc.plan.copy()

    def failing_qp(*_):  # what CasADi raises when the QP plugin reports a failure
        raise RuntimeError("Error in Function::call for 'sqp_iteration': conic process failed")

    mpc.iteration = failing_qp
    _, u, _ = run_closed_loop(cfg, mpc, steps=14)
    assert mpc.stats.failures == 14 and mpc.stats.safe_stops == 14 - 11
    assert np.all(np.isfinite(u))
    np.testing.assert_allclose(mpc.u_prev, 0.0)  # the plan ran out: a safe stop
    assert u[0, 0] == pytest.approx(0.2 * plan[0, 0] + 0.8 * plan[1, 0], abs=0.2)  # shifted plan, smoothed
    assert set(mpc.stats.status[-14:]) == {"qp_failed"}


def test_an_infeasible_qp_is_a_failure_and_a_safe_stop() -> None:
    """The real QP: a front-flipper floor of 1.0 rad is out of reach at ŝ_1 within the rate bound;
    a pitch floor of 1.1 rad no input can move (the analytic model never pitches)."""
    for lower in ("[-1e6,-1e6,-1.2,1.0,-1.0472]", "[-1e6,-1e6,1.1,-1.0472,-1.0472]"):
        cfg = config("controller=nmpc_fixed", "terrain=flat", f"controller.state_bounds.lower={lower}")
        mpc = NeuralMpc(NmpcSpec.from_config(cfg), analytic_model(32, 4, 0.1))
        _, u, _ = run_closed_loop(cfg, mpc, steps=3)
        assert mpc.stats.status == ["qp_failed"] * 3 and mpc.stats.safe_stops == 3, lower
        np.testing.assert_allclose(u, 0.0)


def hybrid_model(mode: str, out: Path) -> tuple[ResidualMLP, Path]:
    """A random f_θ whose flipper channels compose as ``model.flippers=mode`` (Δt 0.1, ±1 rad/s, ±1.0472 rad)."""
    flippers = FlipperKinematics.build(mode, 0.1, 1.0, 1.0472, 32, 4)
    torch.manual_seed(1)
    model = ResidualMLP(n_inputs(32, 4), 32, 2, flippers=flippers)
    rng = np.random.default_rng(3)
    model.set_normalisation(rng.normal(size=(50, n_inputs(32, 4))), rng.normal(size=(50, 5)) * 0.05)
    meta = {"n_in": n_inputs(32, 4), "n_m": 32, "k": 4, "hidden": 32, "blocks": 2,
            **({} if flippers is None else {"flippers": flippers.to_meta()})}
    export(model, meta, out)
    return model, out / "weights.npz"


def flipper_inputs(rng: np.random.Generator) -> np.ndarray:
    """12 stage inputs whose flipper angles and rates cross every limit of κ, bounds themselves included."""
    X = rng.normal(size=(n_inputs(32, 4), 12)) * 0.3
    newest = 65 + 8 * 3
    X[newest + 3], X[newest + 4] = rng.uniform(-1.1, 1.1, 12), [1.0472, -1.0472, 1.0, 0.99, *rng.uniform(-1, 1, 8)]
    X[-2], X[-1] = rng.uniform(-1.5, 1.5, 12), [1.0, -1.0, 0.3, -0.3, 1.0, 2.0, *rng.uniform(-1, 1, 6)]
    return X


@pytest.mark.parametrize("mode", ["learned", "kinematic", "residual"])
def test_every_flipper_mode_is_the_same_model_in_every_backend(mode, tmp_path) -> None:
    """model.flippers: the generated C, CasADi's VM and torch agree on F and J; in kinematic mode the
    flipper increments are the commanded integration within the servo's limits, to the bit."""
    model, weights = hybrid_model(mode, tmp_path / "model")
    f, jac, _ = learned_model(weights)
    columns = plan_columns(32, 4)
    compiled, _ = compiled_model.build(weights, 12, columns, tmp_path / "build")
    X = flipper_inputs(np.random.default_rng(4))
    (F, J), (F_ref, J_ref) = compiled(X), vm_linearisation(f, jac, 12, columns)(X)
    F, F_ref = np.asarray(F), np.asarray(F_ref)
    np.testing.assert_allclose(F, F_ref, rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(F.T, model.predict(X.T), rtol=1e-4, atol=1e-6)
    loaded, _ = load_checkpoint(weights.parent / "model.pt")  # the checkpoint (L4CasADi's path) composes alike
    np.testing.assert_array_equal(loaded.predict(X.T), model.predict(X.T))
    J, J_ref = np.asarray(ca.densify(J)), np.asarray(ca.densify(J_ref))
    np.testing.assert_allclose(J, J_ref, rtol=1e-5, atol=1e-6 * np.abs(J_ref).max())
    theta, omega = X[[89 + 3, 89 + 4]], X[[-2, -1]]
    commanded = np.clip(theta + np.clip(omega, -1.0, 1.0) * 0.1, -1.0472, 1.0472) - theta
    if mode == "kinematic":
        np.testing.assert_array_equal(F[3:], commanded)
        np.testing.assert_array_equal(F_ref[3:], commanded)
        # no input but the pair's own θ and ω moves its increment (stage 0's block of J)
        v_theta, v_omega = 89 + 3 - 65, n_inputs(32, 4) - 2 - 65
        for pair in (0, 1):
            assert set(np.flatnonzero(J[3 + pair, :len(columns)])) <= {v_theta + pair, v_omega + pair}
    else:
        assert not np.allclose(F[3:], commanded, atol=1e-3)  # the network's output reaches the flippers


TARGETS = ("native", "x86-64-v3", "x86-64")  # this CPU (AVX-512 or AVX2), AVX2 + FMA, SSE2 only


def test_the_compiled_model_gives_the_same_bits_on_every_target(random_model, tmp_path, monkeypatch) -> None:
    """Builds for this CPU, AVX2 and SSE2 give bit-identical F and J; with FMA contraction left to the
    compiler they would not (the check can fail)."""
    _, weights = random_model
    f, _, _ = learned_model(weights)
    columns = Problem.build(f, 12, 32, 4).columns
    X = np.random.default_rng(5).normal(size=(n_inputs(32, 4), 12))

    def outputs(march: str, build_dir: Path) -> list[np.ndarray]:
        compiled, _ = compiled_model.build(weights, 12, columns, build_dir, march)
        F, J = compiled(X)
        return [np.asarray(F), np.asarray(J.nonzeros())]

    native = outputs("native", tmp_path / "a")
    for march in TARGETS[1:]:
        for got, want in zip(outputs(march, tmp_path / "a"), native, strict=True):
            np.testing.assert_array_equal(got, want)
    flags = compiled_model.cflags
    monkeypatch.setattr(compiled_model, "cflags", lambda march: [f for f in flags(march) if f != "-ffp-contract=off"])
    fused, unfused = outputs("x86-64-v3", tmp_path / "b"), outputs("x86-64", tmp_path / "b")
    assert not np.array_equal(fused[0], unfused[0])


def test_a_closed_loop_is_the_same_bits_for_every_target(trained_weights) -> None:
    """The NMPC (model and plan functions compiled per target) drives the same trajectory to the last bit."""
    logs = []
    for march in TARGETS:
        cfg = config("controller=nmpc_fixed", "terrain=block", f"controller.solver.march={march}")
        f, _, _ = learned_model(trained_weights)
        spec = NmpcSpec.from_config(cfg)
        mpc = NeuralMpc(spec, f, model_functions(spec.model(trained_weights)))
        _, commands, log = run_closed_loop(cfg, mpc, steps=60)
        logs.append((commands, log["state"]))
    for commands, states in logs[1:]:
        np.testing.assert_array_equal(commands, logs[0][0])
        np.testing.assert_array_equal(states, logs[0][1])


def test_closed_loop_on_a_block_with_the_learned_model(trained_weights) -> None:
    # the small test model stalls at the block's face when eq. 14's ramp starts below v_ref (the trained
    # model does not: every comparison run reaches the goal), so the ramp's floor is v_ref here
    cfg = config("controller=nmpc_fixed", "terrain=block", "controller.v0=0.3")
    f, _, _ = learned_model(trained_weights)
    spec = NmpcSpec.from_config(cfg)
    mpc = NeuralMpc(spec, f, model_functions(spec.model(trained_weights)))
    ep, _, log = run_closed_loop(cfg, mpc)
    assert ep.success, f"x={log['state'][-1, 0]:.2f}, failures={mpc.stats.failures}"
    climbed = log["state"][:, 1].max() - log["state"][0, 1]
    assert mpc.stats.safe_stops == 0 and climbed > 0.8 * cfg.terrain.height  # over the block, not through it


def _largest_plan_step(trained_weights: Path, limited: bool) -> float:
    """Over 25 cycles on the block: the largest stage-to-stage change of any plan, from the command
    before it, as a multiple of its channel's rate limit."""
    cfg = config("controller=nmpc_fixed", "terrain=block", f"controller.plan_rate_limit={str(limited).lower()}")
    f, _, _ = learned_model(trained_weights)
    spec = NmpcSpec.from_config(cfg)
    mpc = NeuralMpc(spec, f, model_functions(spec.model(trained_weights)))
    steps, before = [], [np.array([spec.v0, 0.0, 0.0])]

    def record(obs, u, nxt) -> None:
        steps.append(np.max(np.abs(np.diff(np.vstack([before[-1], mpc.plan]), axis=0)) / np.array(mpc.du_limits())))
        before.append(u)

    with Episode.from_config(cfg, build_terrain(TerrainSpec.from_config(cfg.terrain), D_M), 0) as ep:
        drive(ep, mpc, ep.reset(), record, max_steps=25)
    assert mpc.stats.failures == 0
    return float(max(steps))


def test_a_rate_limited_plan_moves_no_channel_faster_than_the_applied_control(trained_weights) -> None:
    """``controller.plan_rate_limit``: every plan's stage-to-stage change, from the command before it,
    within Δu_max (speed) and flipper_du_max (flippers); without it the learned model's plans jump."""
    assert _largest_plan_step(trained_weights, True) <= 1 + 1e-6 < _largest_plan_step(trained_weights, False)

def test_bad_construction_is_a_clear_error() -> None:
    cfg = config("controller=nmpc_fixed")
    with pytest.raises(InputError, match="n_m=32, k=4"):
        NeuralMpc(NmpcSpec.from_config(cfg), analytic_model(16, 4, 0.1))
    with pytest.raises(ConfigError, match="W_pitch"):
        NmpcParams.from_config(config("controller=nmpc_fixed", "controller.params.W_pitch=0").controller.params)
    with pytest.raises(ConfigError, match="v_min"):
        NmpcParams.from_config(config("controller=nmpc_fixed", "controller.params.v_min=0.6").controller.params)
    for bad in ("halvings=-1", "rti_iterations=0"):
        with pytest.raises(ConfigError, match=bad):
            NmpcSpec.from_config(config("controller=nmpc_fixed", f"controller.solver.{bad}"))
    for bad in ("lower=[-1,-1,1.2,-1,-1]", "upper=[1,1,1]"):  # a pitch floor above its ceiling; 3 values
        with pytest.raises(ConfigError, match=r"controller\.state_bounds"):
            NmpcSpec.from_config(config("controller=nmpc_fixed", f"controller.state_bounds.{bad}"))
    with pytest.raises(ConfigError, match="model='tensorrt'"):
        NmpcSpec.from_config(config("controller=nmpc_fixed", "controller.solver.model=tensorrt"))
    with pytest.raises(ConfigError, match="R_v"):
        NmpcParams.from_config(config("controller=nmpc_fixed", "controller.params.R_v=-1").controller.params)


def test_bench_nmpc_runs_every_backend_at_a_small_scale(trained_weights, tmp_path, mlflow_db) -> None:
    """stage=bench bench=nmpc end to end (timings are reported, never asserted)."""
    import json

    from tests.conftest import run_cli

    proc = run_cli("stage=bench", "bench=nmpc", f"model.weights={trained_weights}", "bench.cycles=12",
                   "bench.converged_iterations=8", "bench.ipopt_every=12", "bench.widths=[32]",
                   "bench.closed_loop.terrains=[block]", "bench.closed_loop.repeats=1",
                   "bench.closed_loop.max_cycles=12",
                   mlflow_uri=mlflow_db, out_dir=tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    assert metrics["problems"] == 12 and metrics["rti_failures"] == 0 and metrics["ipopt_failures"] == 0
    assert metrics["x86_64_v3_identical_plans"] == 12  # AVX2 + FMA build, the same bits as this CPU's
    for backend in ("cycle", "cycle_x86_64_v3", "cycle_casadi", "cycle_converged", "solve_ipopt", "cycle_hidden32"):
        assert 0 < metrics[f"wall_{backend}_ms_median"] <= metrics[f"wall_{backend}_ms_p99"]
    assert np.isfinite([metrics["rti_cost_gap_median"], metrics["closed_loop_cost_gap"]]).all()
    assert metrics["closed_loop_rti_block_0_cycles"] == metrics["closed_loop_converged_block_0_cycles"] == 12
    gap = [metrics[f"closed_loop_cost_gap{end}"] for end in ("_low", "", "_high")]
    assert gap == sorted(gap)  # the bootstrap interval brackets the estimate
    table = (tmp_path / "table.txt").read_text()
    assert "rti_compiled" in table and "ipopt" in table and "l4casadi" in table
