"""The PyBullet world: terrains, sensing, determinism, IMU, tip-over, geometric baseline, Gymnasium env."""

import json
import math
import re

import numpy as np
import pytest
from hydra import compose, initialize_config_dir

from pipeline import CONF_DIR
from pipeline.control.geometric import GeometricController
from pipeline.errors import ConfigError
from pipeline.imu.readers import read_log
from pipeline.sim import loop
from pipeline.sim.episode import Episode
from pipeline.sim.sensors import HistoryBuffer, build_height_map, height_sequence
from pipeline.sim.specs import RobotSpec, SimSpec, TerrainSpec
from pipeline.sim.terrain import build_terrain
from pipeline.tracking.rerun import entity_paths
from tests.conftest import error_lines, layout_gaps, mlflow_runs, rerun_cli, run_cli

D_M = 0.0625


def config(*overrides: str):
    with initialize_config_dir(version_base="1.3", config_dir=str(CONF_DIR)):
        return compose("config", overrides=["controller=geometric", *overrides])


def drive(cfg, steps: int | None = None, seed: int = 0):
    """Run the geometric controller; return the finished episode (closed) and its log arrays."""
    terrain = build_terrain(TerrainSpec.from_config(cfg.terrain), D_M)
    ctrl = GeometricController.from_config(cfg.controller, cfg.robot, D_M)
    with Episode.from_config(cfg, terrain, seed) as ep:
        loop.drive(ep, ctrl, ep.reset(), max_steps=steps)
        return ep, ep.log.arrays()


CASES = {
    "block_0.15": ["terrain=block", "terrain.height=0.15"],
    "block_0.20": ["terrain=block", "terrain.height=0.20"],
    "up_0.15_0.30": ["terrain=stairs_up", "terrain.riser=0.15", "terrain.tread=0.30"],
    "up_0.17_0.29": ["terrain=stairs_up", "terrain.riser=0.17", "terrain.tread=0.29"],
    "up_0.20_0.28": ["terrain=stairs_up", "terrain.riser=0.20", "terrain.tread=0.28"],
    "down_0.15_0.30": ["terrain=stairs_down", "terrain.riser=0.15", "terrain.tread=0.30"],
    "down_0.17_0.29": ["terrain=stairs_down", "terrain.riser=0.17", "terrain.tread=0.29"],
    "down_0.20_0.28": ["terrain=stairs_down", "terrain.riser=0.20", "terrain.tread=0.28"],
}


@pytest.mark.parametrize("case", CASES)
def test_geometric_controller_traverses(case) -> None:
    ep, log = drive(config(*CASES[case]))
    assert ep.success and not ep.tipped, f"{case}: x={log['state'][-1, 0]:.2f} of goal {ep.terrain.goal_x:.2f}"
    assert ep.t <= 60.0
    if "up" in case or "block" in case:
        assert log["state"][:, 2].max() > np.radians(15)  # it really pitched up over the obstacle


def test_flat_drives_straight() -> None:
    ep, log = drive(config("terrain=flat"))
    assert ep.success
    heading_drift = np.abs(log["rates"][:, 7]).max()  # yaw relative to the start heading
    lateral = np.abs(log["rates"][:, 6] - log["rates"][0, 6]).max()
    assert heading_drift < np.radians(2.0) and lateral < 0.05
    assert np.abs(log["state"][:, 2]).max() < np.radians(2.0)  # level


def test_the_flipper_rules_visit_every_sample_within_reach_that_a_full_scan_finds() -> None:
    """FlipperRules._past looks only at the samples near a pivot. Over random terrain and pivots, some exactly
    on a sample or exactly a reach from one, it finds the samples, and φ bit for bit, that scanning all of
    M_t gives."""
    cfg = config()
    rules = GeometricController.from_config(cfg.controller, cfg.robot, D_M).rules
    xs = rules.offsets(32).tolist()
    rng = np.random.default_rng(0)
    pivots = [*rng.uniform(-1.0, 1.0, 300), *xs[10:-10], *(x - rules.reach for x in xs[10:-10]),
              *(x + rules.reach for x in xs[10:-10])]
    for x in pivots:
        heights, z = rng.normal(0.0, 0.1, len(xs)).tolist(), float(rng.normal(0.0, 0.1))
        for outwards in (1.0, -1.0):
            full = [(math.atan2(h + rules.clearance - z, d), h) for xi, h in zip(xs, heights, strict=True)
                    if 0.0 < (d := outwards * (xi - x)) <= rules.reach]
            phi, within = rules._past(xs, heights, x, z, outwards)
            assert full and within == [h for _, h in full], (x, outwards)
            assert phi == max(p for p, _ in full)


def test_same_seed_same_trajectory_bit_for_bit() -> None:
    cfg = config("terrain=stairs_up")
    _, a = drive(cfg, steps=40, seed=3)
    _, b = drive(cfg, steps=40, seed=3)
    _, c = drive(cfg, steps=40, seed=4)
    for key in ("state", "imu", "height_sequence", "command"):
        assert np.array_equal(a[key], b[key]), key
    assert not np.array_equal(a["imu"], c["imu"])  # the seed does drive the noise


@pytest.mark.parametrize("source", ["prior", "scan"])
def test_height_sequence_matches_the_terrain_within_one_cell(source) -> None:
    cfg = config("terrain=stairs_up", f"sim.heightmap.source={source}")
    terrain = build_terrain(TerrainSpec.from_config(cfg.terrain), D_M)
    with Episode.from_config(cfg, terrain, 0) as ep:
        obs = ep.reset()
        x = obs.state[0]
        offsets = np.arange(-32, 33) * D_M
        truth = np.stack([terrain.height(x + offsets + d) for d in (-D_M, 0.0, D_M)])
        m = obs.height_sequence
        within = (m >= truth.min(0) - 0.02) & (m <= truth.max(0) + 0.02)  # 2 cm: lidar range noise
        # the prior survey sees everything; the onboard scan, from 0.42 m up, up to the first step's top
        visible = offsets <= (1.0 + 0.29 - x if source == "scan" else np.inf)
        assert within[visible].all(), np.flatnonzero(~within & visible)


def test_height_map_builder_on_any_cloud() -> None:
    rng = np.random.default_rng(0)
    xy = rng.uniform([-2, -0.3], [2, 0.3], (20000, 2))
    z = np.where(xy[:, 0] > 0.5, 0.2, 0.0)
    hmap = build_height_map(np.column_stack([xy, z]), (0.0, 0.0), D_M, 2.0, 0.3)
    m = height_sequence(hmap, 0.0, 0.0, 0.0, 16, D_M)
    xs = np.arange(-16, 17) * D_M
    assert np.all(np.abs(m - np.where(xs > 0.5, 0.2, 0.0))[np.abs(xs - 0.5) > D_M] < 1e-9)
    with pytest.raises(Exception, match="N×3"):
        build_height_map(np.zeros((5, 2)), (0, 0), D_M, 1, 1)


def test_history_buffer_is_map_attached() -> None:
    buf = HistoryBuffer(3)
    for i in range(4):
        buf.push(np.array([1.0 + i, 0.1, 0.0, 0.0, 0.0]), np.array([0.3, 0.0, 0.0]))
    b = buf.map_attached(x_anchor=4.0)
    assert b.shape == (3, 8)
    np.testing.assert_allclose(b[:, 0], [-2.0, -1.0, 0.0])  # x̃ = x − x_t, oldest first


def test_imu_at_rest_reads_gravity() -> None:
    cfg = config("terrain=flat", "sim.imu.accel_noise_std=0.0", "sim.imu.gyro_noise_std=0.0")
    with Episode.from_config(cfg, build_terrain(TerrainSpec.from_config(cfg.terrain), D_M), 0) as ep:
        obs = loop.drive(ep, lambda _: np.zeros(3), ep.reset(), max_steps=10)
        f = obs.imu[:, :3].mean(0)
        np.testing.assert_allclose(f, [0.0, 0.0, 9.81], atol=0.05)
        np.testing.assert_allclose(obs.imu[:, 3:].mean(0), 0.0, atol=1e-3)


def test_forced_rollover_is_detected() -> None:
    cfg = config("terrain=flat", "sim.start_rpy_deg=[95,0,0]", "sim.start_z_clearance=0.3")
    ep, _ = drive(cfg, steps=30)
    assert ep.tipped and ep.done and not ep.success


def test_gymnasium_checker_passes() -> None:
    import gymnasium as gym
    from gymnasium.utils.env_checker import check_env

    import pipeline.sim.gym_env as gym_env

    env = gym.make(gym_env.ENV_ID, overrides=["terrain=block"])
    check_env(env.unwrapped, skip_render_check=True)
    obs, _ = env.reset(seed=0)
    obs2, _ = env.reset(seed=0)
    assert np.array_equal(obs, obs2)
    rewards, info = [], {}
    for _ in range(20):
        obs, reward, _, _, info = env.step(np.zeros(2, np.float32))
        rewards.append(reward)
    # on flat ground before the block, moving at the fixed speed: no progress reward, no stall, level chassis
    assert env.observation_space.contains(obs) and info["x"] > 0.3
    assert all(-0.05 < r <= 0.0 for r in rewards[2:]), rewards
    env.close()


def test_ftr_reward_charges_a_stall_and_a_roll_over() -> None:
    """FTR-Bench's terms: −stall once the robot has not advanced over stall_steps steps, −rollover on tipping."""
    import pipeline.sim.gym_env as gym_env

    env = gym_env.TrackedRobotEnv(overrides=["terrain=flat", "ppo.gym.action=full"])
    env.reset(seed=0)
    stall = env.env_spec.gym.reward.stall
    rewards = [env.step(np.zeros(3, np.float32))[1] for _ in range(8)]  # v = 0: standing still
    assert all(r <= -stall for r in rewards[env.env_spec.gym.reward.stall_steps:]), rewards
    assert rewards[0] > -stall
    env.close()
    env = gym_env.TrackedRobotEnv(overrides=["terrain=flat", "sim.start_rpy_deg=[95,0,0]", "sim.start_z_clearance=0.3"])
    env.reset(seed=0)
    for _ in range(30):
        _, reward, terminated, _, info = env.step(np.zeros(2, np.float32))
        if terminated:
            break
    assert terminated and info["tipped"] and reward <= -env.env_spec.gym.reward.rollover
    env.close()


@pytest.mark.parametrize(
    ("overrides", "names"),
    [
        (["terrain=stairs_up", "terrain.riser=-0.1"], "terrain.riser"),
        (["terrain=flat", "terrain.goal_x=-1.0"], "terrain.goal_x"),
        (["terrain=block", "terrain.map_resolution=0.1"], "terrain.map_resolution"),
        (["terrain=stairs_down", "terrain.steps=0"], "terrain.steps"),
    ],
)
def test_terrain_that_cannot_be_built(overrides, names) -> None:
    with pytest.raises(ConfigError, match=names.replace(".", r"\.")):
        build_terrain(TerrainSpec.from_config(config(*overrides).terrain), D_M)


def test_bad_terrain_is_a_one_line_error_before_simulating(tmp_path, mlflow_db) -> None:
    proc = run_cli("stage=control", "controller=geometric", "terrain=stairs_up", "terrain.riser=-0.1",
                   mlflow_uri=mlflow_db, out_dir=tmp_path / "out")
    assert proc.returncode == 2
    [line] = error_lines(proc)
    assert "terrain.riser" in line
    assert not (tmp_path / "out" / "episode.rrd").exists()


def test_control_stage_end_to_end(tmp_path, mlflow_db) -> None:
    out = tmp_path / "out"
    proc = run_cli("stage=control", "controller=geometric", "terrain=block", mlflow_uri=mlflow_db, out_dir=out)
    assert proc.returncode == 0, proc.stderr
    # the job ends with its summary: the headline numbers, then where metrics and the recording are
    summary = proc.stdout[proc.stdout.index("control/geometric/block/s0-r0 finished in"):].splitlines()
    assert "success True" in summary[0] and "time_to_goal_s" in summary[0]
    assert summary[1].split()[:2] == ["metrics", str(out / "metrics.json")]
    assert summary[2].split() == ["recording", "rerun", "--bind", "127.0.0.1", str(out / "episode.rrd")]
    [run] = [r for r in mlflow_runs(mlflow_db) if r.data.tags.get("hydra.output_dir") == str(out)]
    assert re.fullmatch(r"control/geometric/block/s0-r0 @\d\d:\d\d:\d\d", run.info.run_name)  # a single job's start
    m = json.loads((out / "metrics.json").read_text())
    for key in ("success", "time_to_goal_s", "max_abs_roll", "max_abs_pitch", "max_abs_roll_rate",
                "max_abs_pitch_rate", "max_abs_ax", "max_abs_az", "wall_real_time_factor"):
        assert key in m, key
    assert m["success"] is True and 0 < m["time_to_goal_s"] <= 60
    assert np.radians(10) < m["max_abs_pitch"] < np.radians(60)
    rrd = out / "episode.rrd"
    assert rerun_cli("rrd", "verify", rrd).returncode == 0
    assert {"/world/terrain", "/world/robot/chassis", "/world/robot/flipper_front_left", "/world/lidar",
            "/world/height_sequence", "/state/pitch", "/command/v", "/imu/specific_force/z"} <= entity_paths(rrd)
    # the geometric controller's layout: its own rule targets, and no NMPC, λ or adaptation panel left empty
    assert layout_gaps(rrd) == (set(), set())
    assert "/rules/theta_front_target" in entity_paths(rrd) and "/lambda/speeds_m_per_s/v_ref" not in entity_paths(rrd)
    imu = read_log(out / "imu.npz", "auto", {"reference": "auto"})  # the IMU stage reads the sim's log
    assert imu.format == "sim" and imu.reference is not None
    assert np.median(np.linalg.norm(imu.accel, axis=1)) == pytest.approx(9.81, abs=0.3)


@pytest.mark.parametrize(("overrides", "says"), [
    (["sim.lidar.rays_per_fan=many"], "sim.lidar.rays_per_fan='many': expected int"),
    (["sim.timeout_s=true"], "sim.timeout_s=True: expected float"),
    (["+sim.lidar.colour=red"], "sim.lidar: unknown key(s) colour; expected mount, azimuths_deg"),
    (["~sim.imu.lowpass_hz"], "sim.imu: missing key(s) lowpass_hz"),
    (["sim.start_rpy_deg=[0,0]"], "sim.start_rpy_deg=[0, 0]: expected 3 values"),
    (["sim.heightmap.source=lidar"], "sim.heightmap.source='lidar'; use prior or scan"),
])
def test_a_sim_spec_names_the_key_that_is_wrong(overrides, says) -> None:
    with pytest.raises(ConfigError) as err:
        SimSpec.from_config(config(*overrides).sim)
    assert str(err.value).startswith(says) and "\n" not in str(err.value)


def test_the_specs_hold_the_config_values_typed() -> None:
    """Counts stay ints, lengths floats (an int in YAML too), lists tuples; a robot check has its one home."""
    cfg = config("terrain=stairs_up", "sim.physics_hz=100", "robot.limits.speed=1")
    sim, robot = SimSpec.from_config(cfg.sim), RobotSpec.from_config(cfg.robot)
    terrain = TerrainSpec.from_config(cfg.terrain)
    assert (sim.physics_hz, sim.lidar.rays_per_fan, sim.lidar.mount) == (100, 40, (0.0, 0.0, 0.3))
    assert robot.limits.speed == 1.0 and type(robot.limits.speed) is float and robot.track.wheels_per_side == 9
    assert (terrain.steps, terrain.riser, terrain.height, terrain.randomize) == (5, 0.17, None, {})
    with pytest.raises(ConfigError, match=r"^robot.track.wheels_per_side and robot.flipper.wheels must be ≥ 2"):
        RobotSpec.from_config(config("robot.flipper.wheels=1").robot)
