"""One episode of any controller, as ``stage=control``, ``stage=generalize`` and ``stage=verify`` run it:
build the controller and the terrain, reset, drive the loop (``pipeline.sim.loop.drive``) with the
Rerun recording next to it, then the raw indicators (Sec. V-D) and the controller's own numbers."""

import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from omegaconf import DictConfig, OmegaConf

from pipeline import timing
from pipeline.control.geometric import GeometricController
from pipeline.errors import ConfigError
from pipeline.imu.readers import write_sim_log
from pipeline.metrics.indicators import indicator_signals, raw_indicators
from pipeline.metrics.penalties import run_penalty
from pipeline.progress import Progress
from pipeline.results import EPISODE_FILE, INDICATORS_FILE, Scalar
from pipeline.sim import recording
from pipeline.sim.episode import Episode, Observation
from pipeline.sim.loop import Controller, drive
from pipeline.sim.specs import TerrainSpec
from pipeline.sim.terrain import Terrain, build_terrain
from pipeline.tracking.mlflow import MlflowRun, config_hash
from pipeline.tracking.rerun import Columns
from pipeline.tracking.rerun import recording as rerun_recording


def nmpc(cfg: DictConfig) -> Controller:
    """The fixed NMPC of this config: its spec, on the weights of ``model.weights`` or of the model store entry
    this config trains (``ModelStore``)."""
    from pipeline.control.nmpc import neural_mpc
    from pipeline.control.specs import NmpcSpec
    from pipeline.kinematics.weights import ModelStore

    return neural_mpc(NmpcSpec.from_config(cfg), ModelStore.from_config(cfg).weights)


def oracle_mpc(cfg: DictConfig) -> Controller:
    """The fixed NMPC with a class's λ from the start: λ_0 plus ``controller.oracle_edits`` (null: the edits
    the rule table gives ``oracle_class``'s instruction), or only their ``oracle_keys``."""
    from pipeline.adapt.clients import RulesClient
    from pipeline.adapt.specs import LlmSpec

    c = cfg.controller
    edits = OmegaConf.to_container(c.oracle_edits, resolve=True) if c.oracle_edits is not None else None
    if edits is None:
        if cfg.llm.provider != "rules":
            raise ConfigError(f"controller={c.name}: a class's λ is the rule table's (llm=rules), not "
                              f"llm.provider={cfg.llm.provider!r}; or give controller.oracle_edits")
        terrain_class, classes = str(c.oracle_class), list(c.guidance.on_class)
        if terrain_class not in classes:
            raise ConfigError(f"controller.oracle_class={terrain_class!r}: one of {', '.join(classes)}")
        rules = RulesClient(LlmSpec.from_config(cfg.llm))
        _, edits = rules.edits_for(terrain_class, str(c.guidance.on_class[terrain_class]))
    if c.oracle_keys is not None:
        if unknown := set(c.oracle_keys) - set(edits):
            raise ConfigError(f"controller.oracle_keys: {sorted(unknown)} are not among the edits {sorted(edits)}")
        edits = {k: edits[k] for k in c.oracle_keys}
    mpc = nmpc(cfg)
    mpc.set_params(replace(mpc.params, **edits))
    return mpc


def make_controller(cfg: DictConfig, out_dir: Path | None = None) -> Controller:
    """The controller ``cfg.controller`` names. Each kind imports what it needs here, so that a geometric
    episode loads neither CasADi nor the LLM clients, and none loads torch but the PPO policy."""
    # the NMPC variants name the controller they build (``kind``); geometric and ppo are their own kind
    # (a key in geometric.yaml would change the dataset's hash: its driver is the geometric controller)
    kind = cfg.controller.get("kind", cfg.controller.name)
    if kind == "geometric":
        return GeometricController.from_config(cfg.controller, cfg.robot, float(cfg.sim.sensing.d_m))
    if kind == "ppo":
        from pipeline.baselines.ppo import PpoController

        return PpoController.from_config(cfg)
    if kind == "nmpc_fixed":
        return nmpc(cfg)
    if kind == "nmpc_oracle":
        return oracle_mpc(cfg)
    if kind == "nmpc_adaptive":
        from pipeline.adapt.adaptive import AdaptiveNmpc
        from pipeline.adapt.regulator import LanguageRegulator
        from pipeline.adapt.specs import AdaptationSpec, LlmSpec

        spec = AdaptationSpec.from_config(cfg)
        regulator = LanguageRegulator(LlmSpec.from_config(cfg.llm), spec.editable, spec.choices,
                                      float(cfg.sim.control_dt), float(cfg.controller.terminal_scale), out_dir)
        return AdaptiveNmpc(nmpc(cfg), regulator, spec)
    raise ConfigError(f"controller.kind={kind!r} is not a controller; available: geometric, nmpc_fixed, "
                      "nmpc_oracle, nmpc_adaptive, ppo")


@dataclass
class EpisodeResult:
    metrics: dict[str, Scalar]
    log: dict[str, np.ndarray]  # the episode log's arrays
    terrain: Terrain
    controller: Controller


def run_episode(cfg: DictConfig, out_dir: Path, run: MlflowRun, terrain_cfg: DictConfig | None = None) -> EpisodeResult:
    """The episode on ``terrain_cfg`` (default ``cfg.terrain``); writes episode.npz, imu.npz, episode.rrd and
    what the controller writes (the adaptive one: adaptation.jsonl)."""
    episode_seed = int(cfg.seed) + int(cfg.repeat)  # a repeat varies sensor noise and start pose, not the model
    build = time.perf_counter()
    terrain = build_terrain(TerrainSpec.from_config(terrain_cfg if terrain_cfg is not None else cfg.terrain),
                            float(cfg.sim.sensing.d_m),
                            np.random.default_rng(episode_seed))
    controller = make_controller(cfg, out_dir)
    layout = recording.views(controller.panels)
    with Episode.from_config(cfg, terrain, episode_seed) as episode, \
            rerun_recording(out_dir, "episode", str(cfg.tracking.rerun.app_id), run, views=layout,
                            recording_id=f"episode-{config_hash(cfg)}") as rec:
        obs = episode.reset()
        x0 = float(obs.state[0])
        with Progress(terrain.goal_x - x0, f"{cfg.controller.name} on {terrain.name}", "m", decimals=2) as bar:
            recording.log_scene(rec, episode)
            cols = Columns(rec)
            timing.add("build", time.perf_counter() - build)

            # the loop's split (timing.json): the controller, the recording, and the physics the rest
            def command(o: Observation) -> np.ndarray:
                with timing.phase("loop.controller"):
                    return controller(o)

            def logged(_, u: np.ndarray, nxt) -> None:
                with timing.phase("loop.recording"):
                    recording.log_step(cols, episode, nxt, u)
                    controller.log(cols)
                bar.set(float(nxt.state[0]) - x0, t=f"{nxt.t:.1f}s")

            t0 = time.process_time()
            with timing.phase("loop"):
                try:
                    drive(episode, command, obs, logged)
                finally:  # an interrupted episode keeps what it logged
                    with timing.phase("loop.recording"):
                        cols.send()
            cpu = time.process_time() - t0
            artifacts = time.perf_counter()
            recording.log_imu(rec, episode.log)
            recording.log_height_map(rec, episode)  # as built by the end (sim.heightmap.source=scan grows it)
            log = episode.log.arrays()
            end = "tipped over" if episode.tipped else "timeout"
            bar.close(f"goal in {episode.t:.1f} s" if episode.success else
                      f"{end} at x = {log['state'][-1, 0]:.2f} m after {episode.t:.1f} s")
        np.savez_compressed(out_dir / EPISODE_FILE, **{k: log[k] for k in (
            "t", "state", "command", "height_sequence", "history", "rates", "chassis_impulse")})
        write_sim_log(out_dir / "imu.npz", log["imu_t"], log["imu"][:, :3], log["imu"][:, 3:], log["true_speed"])
        # the indicators' signals against time and x at IMU rate: windows of an episode (the event-aligned view)
        np.savez_compressed(out_dir / INDICATORS_FILE, t=log["imu_t"],
                            x=np.interp(log["imu_t"], log["t"], log["state"][:, 0]), **indicator_signals(log))
        success, tipped, sim_t = episode.success, episode.tipped, episode.t
    metrics: dict[str, Scalar] = {
        "controller": cfg.controller.name, "terrain": terrain.name, "seed": int(cfg.seed), "repeat": int(cfg.repeat),
        "success": success,
        "tipped": tipped,
        "sim_time_s": sim_t,
        "final_x": float(log["state"][-1, 0]), "goal_x": terrain.goal_x,
        **{f"terrain_{k}": v for k, v in terrain.params.items()},
        **raw_indicators(log, float(cfg.sim.impact_impulse)),
        "wall_real_time_factor": sim_t / max(cpu, 1e-9),
    }
    if success:
        metrics["time_to_goal_s"] = sim_t
    metrics["penalty_physical"] = run_penalty(metrics, dict(cfg.compare.scales))
    metrics["sweep_objective"] = metrics["penalty_physical"] + float(cfg.compare.failure_cost) * (not success)
    metrics |= controller.metrics(out_dir, run)
    timing.add("artifacts", time.perf_counter() - artifacts)
    return EpisodeResult(metrics, log, terrain, controller)
