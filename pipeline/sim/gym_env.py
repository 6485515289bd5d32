"""Gymnasium env over the same episode runner, for RL baselines (FTR-Bench style).

Registered as ``lgnmpc/TrackedRobot-v0`` when this module is imported::

    env = gym.make("lgnmpc/TrackedRobot-v0", overrides=["terrain=block", "seed=3"], render_mode="rgb_array")

``overrides`` are the CLI's Hydra overrides (``conf/``: terrain, sim, robot, ppo.gym, …), composed
into the env's config; ``cfg=`` passes a composed config instead. ``render_mode="rgb_array"``: a side
view following the robot through PyBullet's software renderer (works headless). Action: the two flipper-pair
rates in [-1, 1] × the rate limit at a fixed forward speed (``ppo.gym.action=flippers``, as
FTR-Bench), or the full u = [v, ω_f, ω_r] (``full``). Observation (float32): the height sequence
relative to the chassis z, then [roll, pitch, roll rate, pitch rate, θ_f, θ_r, v].

Reward per control step, after FTR-Bench (weights in ``ppo.gym.reward``):
  + progress · Δx                       (forward progress, m)
  − stall        if Δx < stall_dx       (not moving)
  − pitch · max(|θ_p| − 30°, 0)²        (excess pitch)
  − roll · φ²
  − rates · (φ̇² + θ̇_p²)
  + goal         on reaching the goal;  − rollover on tipping over.
"""

from typing import ClassVar

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from omegaconf import DictConfig

from pipeline.sim.episode import Episode, Observation
from pipeline.sim.terrain import build_terrain

ENV_ID = "lgnmpc/TrackedRobot-v0"


def compose_config(overrides: list[str]) -> DictConfig:
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    from pipeline import CONF_DIR

    if GlobalHydra.instance().is_initialized():
        return compose("config", overrides=list(overrides))
    with initialize_config_dir(version_base="1.3", config_dir=str(CONF_DIR)):
        return compose("config", overrides=list(overrides))


class PolicyInterface:
    """What a policy sees and how its action becomes u — shared by the env and ``controller=ppo``."""

    def __init__(self, cfg: DictConfig):
        g = cfg.ppo.gym
        self.full = g.action == "full"
        self.speed = float(g.speed)
        lim = cfg.robot.limits
        self.scale = np.array([float(lim.speed), float(lim.flipper_rate), float(lim.flipper_rate)])
        n = 2 * int(cfg.sim.sensing.n_m) + 1
        self.action_space = spaces.Box(-1.0, 1.0, (3 if self.full else 2,), np.float32)
        high = np.array([5.0] * n + [np.pi, np.pi, 50.0, 50.0, np.pi, np.pi, 5.0], np.float32)
        self.observation_space = spaces.Box(-high, high, dtype=np.float32)

    def observe(self, obs: Observation) -> np.ndarray:
        proprio = [obs.roll, obs.state[2], obs.roll_rate, obs.pitch_rate, obs.state[3], obs.state[4], obs.speed]
        o = np.concatenate([obs.height_sequence - obs.state[1], proprio]).astype(np.float32)
        return np.clip(o, self.observation_space.low, self.observation_space.high)

    def command(self, action) -> np.ndarray:
        a = np.clip(np.asarray(action, float), -1.0, 1.0)
        return a * self.scale if self.full else np.array([self.speed, *(a * self.scale[1:])])


class TrackedRobotEnv(gym.Env):
    metadata: ClassVar[dict] = {"render_modes": ["rgb_array"], "render_fps": 10}
    RENDER_SIZE = (320, 240)  # width, height of a rendered frame (pixels)

    def __init__(self, cfg: DictConfig | None = None, overrides: list[str] = (), render_mode: str | None = None):
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise ValueError(f"render_mode={render_mode!r}; available: {self.metadata['render_modes']}")
        self.render_mode = render_mode
        self.cfg = cfg if cfg is not None else compose_config(list(overrides))
        self.policy = PolicyInterface(self.cfg)
        self.action_space, self.observation_space = self.policy.action_space, self.policy.observation_space
        self.reward_weights = {k: float(v) for k, v in self.cfg.ppo.gym.reward.items()}
        self.episode: Episode | None = None

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        episode_seed = int(self.np_random.integers(2**31 - 1))
        terrain = build_terrain(self.cfg.terrain, float(self.cfg.sim.sensing.d_m), np.random.default_rng(episode_seed))
        if self.episode is not None:
            self.episode.close()
        self.episode = Episode(self.cfg.sim, self.cfg.robot, terrain, episode_seed)
        self.last = self.episode.reset()
        return self.policy.observe(self.last), {}

    def step(self, action):
        u = self.policy.command(action)
        x_before = self.last.state[0]
        self.last = obs = self.episode.step(u)
        w = self.reward_weights
        dx = obs.state[0] - x_before
        excess_pitch = max(abs(obs.state[2]) - np.radians(30.0), 0.0)
        reward = (w["progress"] * dx - w["stall"] * (dx < w["stall_dx"]) - w["pitch"] * excess_pitch**2
                  - w["roll"] * obs.roll ** 2 - w["rates"] * (obs.roll_rate ** 2 + obs.pitch_rate ** 2))
        terminated = self.episode.success or self.episode.tipped
        if self.episode.success:
            reward += w["goal"]
        if self.episode.tipped:
            reward -= w["rollover"]
        truncated = not terminated and self.episode.done
        info = {"success": bool(self.episode.success), "tipped": bool(self.episode.tipped), "x": float(obs.state[0])}
        return self.policy.observe(obs), float(reward), bool(terminated), bool(truncated), info

    def render(self) -> np.ndarray | None:
        """An RGB frame (height × width × 3, uint8) of the robot from its left side, 2.5 m away."""
        if self.render_mode != "rgb_array" or self.episode is None:
            return None
        from pipeline.sim.bullet import p

        c, (w, h) = self.episode.client, self.RENDER_SIZE
        x, z = float(self.last.state[0]), float(self.last.state[1])
        view = p.computeViewMatrix([x, -2.5, z + 0.6], [x, 0.0, z], [0, 0, 1], physicsClientId=c)
        projection = p.computeProjectionMatrixFOV(50.0, w / h, 0.05, 20.0, physicsClientId=c)
        _, _, rgba, _, _ = p.getCameraImage(w, h, view, projection, renderer=p.ER_TINY_RENDERER, physicsClientId=c)
        return np.asarray(rgba, np.uint8).reshape(h, w, 4)[:, :, :3]

    def close(self) -> None:
        if self.episode is not None:
            self.episode.close()
            self.episode = None


if ENV_ID not in gym.registry:
    gym.register(id=ENV_ID, entry_point="pipeline.sim.gym_env:TrackedRobotEnv")
