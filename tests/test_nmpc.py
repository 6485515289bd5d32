"""Constrained neural MPC: tracking and bounds, run-time λ, buffer recursion, fallback, closed loop."""

import numpy as np
import pytest
import torch

from pipeline.control.nmpc import NeuralMpc, NmpcParams, Problem, analytic_model, learned_model
from pipeline.errors import ConfigError, InputError
from pipeline.kinematics.features import absolute_history, make_inputs, n_inputs, push_history
from pipeline.kinematics.model import ResidualMLP, export
from pipeline.sim.episode import Episode
from pipeline.sim.terrain import build_terrain
from tests.test_sim import D_M, config


def run_closed_loop(cfg, mpc: NeuralMpc, steps: int | None = None):
    with Episode(cfg.sim, cfg.robot, build_terrain(cfg.terrain, D_M), 0) as ep:
        obs = ep.reset()
        commands, n = [], 0
        while not ep.done and (steps is None or n < steps):
            u = mpc(obs)
            commands.append(u)
            obs = ep.step(u)
            n += 1
        return ep, np.array(commands), ep.log.arrays()


def test_tracks_the_speed_reference_within_every_bound() -> None:
    cfg = config("controller=nmpc_fixed", "terrain=flat")
    mpc = NeuralMpc(cfg.controller, cfg.robot, cfg.sim, analytic_model(32, 4, 0.1))
    ep, u, _ = run_closed_loop(cfg, mpc)
    assert ep.success and mpc.stats.failures == 0
    p = mpc.params
    assert np.all(u[:, 0] >= p.v_min - 1e-9) and np.all(u[:, 0] <= p.v_max + 1e-9)
    assert np.all(np.abs(u[:, 1:]) <= cfg.robot.limits.flipper_rate + 1e-9)
    assert np.all(np.abs(np.diff(u, axis=0)) <= p.du_max + 1e-9)  # the rate limit holds on the applied input
    assert np.mean(u[len(u) // 2:, 0]) == pytest.approx(p.v_ref, abs=0.02)  # the ramp reaches v_ref
    assert np.all(mpc.predicted[:, 2:] >= mpc.s_lb[2:] - 1e-6) and np.all(mpc.predicted[:, 2:] <= mpc.s_ub[2:] + 1e-6)


def test_a_lambda_change_takes_effect_without_a_rebuild() -> None:
    cfg = config("controller=nmpc_fixed", "terrain=flat")
    mpc = NeuralMpc(cfg.controller, cfg.robot, cfg.sim, analytic_model(32, 4, 0.1))
    built = (mpc.problem, mpc.problem.f_map, mpc.problem.jac_map, mpc.qp)
    run_closed_loop(cfg, mpc, steps=30)
    fast = mpc.plan[-1, 0]
    mpc.set_params(mpc.params.edited(v_ref=0.15, v_max=0.2))
    _, u, _ = run_closed_loop(cfg, mpc, steps=30)
    assert (mpc.problem, mpc.problem.f_map, mpc.problem.jac_map, mpc.qp) == built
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
    problem = Problem.build(f, 12, 32, 4, jac)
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
    # the gap Jacobian against central finite differences
    w = np.concatenate([S.ravel(), U.ravel()]) + rng.normal(size=96) * 0.01
    _, D = problem.gaps(w, s0, problem.stage_inputs(w, s0, hist, heights))
    eps = 1e-6
    for i in rng.choice(96, 12, replace=False):
        e = np.zeros(96)
        e[i] = eps
        dp, _ = problem.gaps(w + e, s0, problem.stage_inputs(w + e, s0, hist, heights))
        dm, _ = problem.gaps(w - e, s0, problem.stage_inputs(w - e, s0, hist, heights))
        np.testing.assert_allclose(D[:, i], (dp - dm) / (2 * eps), atol=1e-5)
    np.testing.assert_allclose(problem.gaps(np.concatenate([S.ravel(), U.ravel()]), s0,
                                            problem.stage_inputs(np.concatenate([S.ravel(), U.ravel()]), s0, hist,
                                                                 heights))[0], 0.0, atol=1e-9)


class FailingQp:
    def __call__(self, **_):
        return {"x": np.full(96, np.nan)}

    def stats(self):
        return {"success": False}


def test_an_injected_solver_failure_takes_the_fallback_path() -> None:
    cfg = config("controller=nmpc_fixed", "terrain=flat")
    mpc = NeuralMpc(cfg.controller, cfg.robot, cfg.sim, analytic_model(32, 4, 0.1))
    run_closed_loop(cfg, mpc, steps=20)
    plan = mpc.plan.copy()
    mpc.qp = FailingQp()
    _, u, _ = run_closed_loop(cfg, mpc, steps=14)
    assert mpc.stats.failures == 14 and mpc.stats.safe_stops == 14 - 11
    assert np.all(np.isfinite(u))
    np.testing.assert_allclose(mpc.u_prev, 0.0)  # the plan ran out: a safe stop
    assert u[0, 0] == pytest.approx(0.2 * plan[0, 0] + 0.8 * plan[1, 0], abs=0.2)  # shifted plan, smoothed
    assert set(mpc.stats.status[-14:]) == {"qp_failed"}


def test_closed_loop_on_a_block_with_the_learned_model(trained_weights) -> None:
    cfg = config("controller=nmpc_fixed", "terrain=block")
    f, jac, _ = learned_model(trained_weights)
    mpc = NeuralMpc(cfg.controller, cfg.robot, cfg.sim, f, jac)
    ep, _, log = run_closed_loop(cfg, mpc)
    assert ep.success, f"x={log['state'][-1, 0]:.2f}, failures={mpc.stats.failures}"
    climbed = log["state"][:, 1].max() - log["state"][0, 1]
    assert mpc.stats.safe_stops == 0 and climbed > 0.8 * cfg.terrain.height  # over the block, not through it


def test_bad_construction_is_a_clear_error() -> None:
    cfg = config("controller=nmpc_fixed")
    with pytest.raises(InputError, match="n_m=32, k=4"):
        NeuralMpc(cfg.controller, cfg.robot, cfg.sim, analytic_model(16, 4, 0.1))
    with pytest.raises(ConfigError, match="W_pitch"):
        NmpcParams.from_config(config("controller=nmpc_fixed", "controller.params.W_pitch=0").controller.params)
    with pytest.raises(ConfigError, match="v_min"):
        NmpcParams.from_config(config("controller=nmpc_fixed", "controller.params.v_min=0.6").controller.params)
    with pytest.raises(ConfigError, match="R_v"):
        NmpcParams.from_config(config("controller=nmpc_fixed", "controller.params.R_v=-1").controller.params)
