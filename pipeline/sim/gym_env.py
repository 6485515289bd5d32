"""Gymnasium env over the same episode runner, for RL baselines (FTR-Bench style).

Registered as ``lgnmpc/TrackedRobot-v0`` when this module is imported::

    env = gym.make("lgnmpc/TrackedRobot-v0", overrides=["terrain=block", "seed=3"], render_mode="rgb_array")

``overrides`` are the CLI's Hydra overrides (``conf/``: terrain, sim, robot, ppo.gym, …), composed
into the env's config; ``spec=`` passes a ``GymEnvSpec`` instead. ``render_mode="rgb_array"``: a side
view following the robot through PyBullet's software renderer (works headless). Action: the two flipper-pair
rates in [-1, 1] × the rate limit at a fixed forward speed (``ppo.gym.action=flippers``, as
FTR-Bench), or the full u = [v, ω_f, ω_r] (``full``). Observation (float32): the height sequence
relative to the chassis z, then [roll, pitch, roll rate, pitch rate, θ_f, θ_r, v].

Reward per control step and termination: FTR-Bench's crossing task (weights in ``ppo.gym.reward``);
no reward for progress — the speed is fixed, so what a policy earns is how it gets there:
  − stall                 if the robot advanced ≤ stall_dx over the last stall_steps steps (stuck)
  − height · (z − z_rest − max M_t)₊   (the chassis lifted above the highest ground it spans; z_rest:
                                         the COM height at rest on flat ground)
  − pitch · θ_p²          while |θ_p| > pitch_deg (per terrain: FTR-Bench allows 45° on stairs up)
  − roll · φ²
  − rates · (φ̇², θ̇_p², ψ̇²)            (angular rates: jolts and harsh contact)
  + goal on reaching the goal (terminates); − rollover on tipping over (terminates); the timeout truncates.
"""

from collections import deque
from typing import ClassVar

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from pipeline.sim.episode import Episode, Observation
from pipeline.sim.specs import GymEnvSpec
from pipeline.sim.terrain import build_terrain

ENV_ID = "lgnmpc/TrackedRobot-v0"


def composed_spec(overrides: list[str]) -> GymEnvSpec:
    """The env of the config the CLI would compose with ``overrides`` (``gym.make``'s entry)."""
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    from pipeline import CONF_DIR

    if GlobalHydra.instance().is_initialized():
        return GymEnvSpec.from_config(compose("config", overrides=list(overrides)))
    with initialize_config_dir(version_base="1.3", config_dir=str(CONF_DIR)):
        return GymEnvSpec.from_config(compose("config", overrides=list(overrides)))


class PolicyInterface:
    """What a policy sees and how its action becomes u — shared by the env and ``controller=ppo``."""

    def __init__(self, spec: GymEnvSpec):
        """From the env's spec: its action (``gym``), the robot's limits and the height sequence's length."""
        self.full = spec.gym.action == "full"
        self.speed = spec.gym.speed
        limits = spec.robot.limits
        self.scale = np.array([limits.speed, limits.flipper_rate, limits.flipper_rate])
        n = 2 * spec.sim.sensing.n_m + 1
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

    def __init__(self, spec: GymEnvSpec | None = None, overrides: list[str] = (), render_mode: str | None = None):
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise ValueError(f"render_mode={render_mode!r}; available: {self.metadata['render_modes']}")
        self.render_mode = render_mode
        self.env_spec = spec = spec if spec is not None else composed_spec(list(overrides))
        self.policy = PolicyInterface(spec)
        self.action_space, self.observation_space = self.policy.action_space, self.policy.observation_space
        r = spec.gym.reward
        self.reward_weights = {k: getattr(r, k) for k in ("stall", "stall_dx", "height", "pitch", "roll", "goal",
                                                          "rollover")}
        self.rate_weights = np.array(r.rates, float)
        self.pitch_limit = np.radians(r.pitch_deg.get(spec.terrain.name, r.pitch_deg["default"]))
        self.stall_steps = r.stall_steps
        self.z_rest = spec.robot.track.wheel_radius + spec.robot.chassis.z_offset
        self.episode: Episode | None = None

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        episode_seed = int(self.np_random.integers(2**31 - 1))
        spec = self.env_spec
        terrain = build_terrain(spec.terrain, spec.sim.sensing.d_m, np.random.default_rng(episode_seed))
        if self.episode is not None:
            self.episode.close()
        self.episode = Episode(spec.sim, spec.robot, terrain, episode_seed)
        self.last = self.episode.reset()
        self.recent_x = deque([self.last.state[0]], maxlen=self.stall_steps + 1)
        return self.policy.observe(self.last), {}

    def reward(self, before: Observation, obs: Observation) -> float:
        """One step's reward without the terminal terms (the module docstring's terms)."""
        w = self.reward_weights
        self.recent_x.append(obs.state[0])
        advanced = np.clip(np.diff(self.recent_x), 0.0, None).sum()
        stalled = len(self.recent_x) > self.stall_steps and advanced <= w["stall_dx"]
        lifted = max(obs.state[1] - self.z_rest - float(np.max(obs.height_sequence)), 0.0)
        pitch = obs.state[2] if abs(obs.state[2]) > self.pitch_limit else 0.0
        yaw_rate = (obs.yaw - before.yaw) / (obs.t - before.t)
        rates = np.array([obs.roll_rate, obs.pitch_rate, yaw_rate]) ** 2
        return float(-w["stall"] * stalled - w["height"] * lifted - w["pitch"] * pitch ** 2 - w["roll"] * obs.roll ** 2
                     - self.rate_weights @ rates)

    def outcome(self, before: Observation, obs: Observation) -> tuple[float, bool, bool, dict]:
        """The step from ``before`` to ``obs`` just taken: (reward with the terminal terms, terminated,
        truncated, info). Called once a step, in order (the stall term keeps a window of x)."""
        w = self.reward_weights
        reward = self.reward(before, obs)
        terminated = self.episode.success or self.episode.tipped
        if self.episode.success:
            reward += w["goal"]
        if self.episode.tipped:
            reward -= w["rollover"]
        truncated = not terminated and self.episode.done
        info = {"success": bool(self.episode.success), "tipped": bool(self.episode.tipped), "x": float(obs.state[0])}
        return float(reward), bool(terminated), bool(truncated), info

    def step(self, action):
        before = self.last
        self.last = obs = self.episode.step(self.policy.command(action))
        return self.policy.observe(obs), *self.outcome(before, obs)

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
