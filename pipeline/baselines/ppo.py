"""The PPO baseline (Sec. V-D) with stable-baselines3 on ``lgnmpc/TrackedRobot-v0``.

Training: one env per terrain of ``ppo.terrains`` (geometry drawn per episode; several run a process each);
FTR-Bench's action (flipper-pair rates at a fixed speed), observation, reward and termination
(``ppo.gym``); the learning curve (mean episode return, length, success) goes to MLflow at every
rollout; checkpoints every ``ppo.checkpoint_every`` steps. The policy is stored by config hash so
``controller=ppo`` finds it, like the kinematics model store. ``evaluate`` plays any policy on the
same env and seeds, so a learned policy is read against chance and against the geometric controller.
"""

import json
import signal
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from pipeline.errors import InputError, first_line
from pipeline.progress import Progress
from pipeline.results import atomic_path, write_text
from pipeline.sim.episode import Observation
from pipeline.sim.gym_env import PolicyInterface, TrackedRobotEnv
from pipeline.sim.loop import Controller, Panel, drive
from pipeline.sim.specs import GymEnvSpec
from pipeline.specs import build_spec
from pipeline.tracking.content import content_hash
from pipeline.tracking.mlflow import MlflowRun

if TYPE_CHECKING:  # the Rerun SDK loads with the recording, not in the trainer's processes
    from pipeline.tracking.rerun import Columns


@dataclass(frozen=True)
class PolicyStore:
    """Where ``stage=train_ppo`` puts the policy a config describes: ``ppo.store/<hash>``, the hash of what
    determines it (ppo with its env, not its evaluation; sim, robot and the seed)."""

    hash: str
    directory: Path

    @classmethod
    def from_config(cls, cfg: Mapping[str, Any]) -> "PolicyStore":
        digest = content_hash(cfg, ("ppo", "sim", "robot", "seed"), exclude=("ppo.held_out", "ppo.evaluation"))
        return cls(digest, Path(cfg["ppo"]["store"]) / digest)

    @property
    def policy(self) -> Path:
        return self.directory / "ppo.zip"


@dataclass(frozen=True)
class Hyperparameters:
    """``ppo``'s own keys: stable-baselines3's PPO hyper-parameters, the network, the step budget and the
    checkpoint period."""

    total_steps: int
    n_steps: int
    batch_size: int
    n_epochs: int
    learning_rate: float
    gamma: float
    gae_lambda: float
    clip_range: float
    target_kl: float
    ent_coef: float
    net_arch: tuple[int, ...]
    checkpoint_every: int


@dataclass(frozen=True)
class PpoSpec:
    """``ppo``: PPO's hyper-parameters, one training env per terrain of ``ppo.terrains``, the seed and the store
    the policy goes to."""

    hyper: Hyperparameters
    seed: int
    envs: tuple[GymEnvSpec, ...]
    store: PolicyStore

    @classmethod
    def from_config(cls, cfg: Mapping[str, Any]) -> "PpoSpec":
        ppo = cfg["ppo"]
        hyper = build_spec(Hyperparameters, ppo, "ppo", ignore=("store", "terrains", "held_out", "evaluation", "gym"))
        envs = tuple(GymEnvSpec.from_config(cfg, t, f"ppo.terrains.{name}") for name, t in ppo["terrains"].items())
        return cls(hyper, int(cfg["seed"]), envs, PolicyStore.from_config(cfg))


def make_envs(specs: tuple[GymEnvSpec, ...], seed: int):
    """Several envs run in a process each (each has its own simulator and RNG, so the steps are those of one
    process), their rewards as float32 as one process keeps them: the same policy and returns, on every core."""
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecEnvWrapper, VecMonitor

    class Float32Rewards(VecEnvWrapper):
        def reset(self):
            return self.venv.reset()

        def step_wait(self):
            obs, rewards, dones, infos = self.venv.step_wait()
            return obs, rewards.astype(np.float32), dones, infos

    in_processes = len(specs) > 1  # a single env gains nothing from a process of its own

    def env_for(spec: GymEnvSpec):
        def make() -> TrackedRobotEnv:
            if in_processes:  # this is the env's own process: Ctrl-C is the trainer's to handle (it closes its envs)
                signal.signal(signal.SIGINT, signal.SIG_IGN)
            return TrackedRobotEnv(spec)
        return make

    makers = [env_for(spec) for spec in specs]
    envs = SubprocVecEnv(makers, start_method="spawn") if in_processes else DummyVecEnv(makers)
    envs.seed(seed)
    return VecMonitor(Float32Rewards(envs), info_keywords=("success",))


def train(spec: PpoSpec, run: MlflowRun) -> dict[str, float | int]:
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback, CallbackList, CheckpointCallback

    curve: list[dict[str, float]] = []

    class LearningCurve(BaseCallback):
        """Per rollout: mean return, length and success of the episodes finished so far (last 20)."""

        def __init__(self) -> None:
            super().__init__()
            self.episodes: list[tuple[float, int, float]] = []

        def _on_step(self) -> bool:
            bar.set(self.num_timesteps)
            for info in self.locals["infos"]:
                if "episode" in info:
                    self.episodes.append((info["episode"]["r"], info["episode"]["l"], float(info.get("success", 0))))
            return True

        def _on_rollout_end(self) -> None:
            if self.episodes:
                last = np.array(self.episodes[-20:])
                point = {"ppo.ep_return_mean": float(last[:, 0].mean()), "ppo.ep_length_mean": float(last[:, 1].mean()),
                         "ppo.success_rate": float(last[:, 2].mean()), "ppo.episodes": len(self.episodes)}
                curve.append({"timesteps": self.num_timesteps, **point})
                run.log_metrics(point, step=self.num_timesteps)

    p = spec.hyper
    envs = make_envs(spec.envs, spec.seed)
    model = PPO("MlpPolicy", envs, learning_rate=p.learning_rate, n_steps=p.n_steps, batch_size=p.batch_size,
                n_epochs=p.n_epochs, gamma=p.gamma, gae_lambda=p.gae_lambda, clip_range=p.clip_range,
                target_kl=p.target_kl, ent_coef=p.ent_coef, policy_kwargs={"net_arch": list(p.net_arch)},
                seed=spec.seed, device="cpu", verbose=0)
    store = spec.store.directory
    checkpoints = CheckpointCallback(max(p.checkpoint_every // envs.num_envs, 1), str(store / "checkpoints"),
                                     name_prefix="ppo")
    rollout = p.n_steps * envs.num_envs  # PPO stops at the first whole rollout past total_steps
    try:
        with Progress(-(-p.total_steps // rollout) * rollout, "train_ppo", "step") as bar:
            model.learn(total_timesteps=p.total_steps, callback=CallbackList([LearningCurve(), checkpoints]))
            bar.close(f"{len(curve)} rollouts, success {curve[-1]['ppo.success_rate']:.2f} (last 20 episodes)"
                      if curve else "no episode finished")
    finally:
        envs.close()
    with atomic_path(spec.store.policy) as tmp:  # the policy controller=ppo loads: whole or absent
        model.save(tmp)
    write_text(store / "curve.json", json.dumps(curve, indent=1))
    return {"timesteps": int(model.num_timesteps), "rollouts": len(curve),
            **({k: v for k, v in curve[-1].items() if k != "timesteps"} if curve else {}),
            "store": str(store), "curve": curve}


EnvPolicy = Callable[[Observation, np.ndarray, np.random.Generator], np.ndarray]
"""(the env's last ``Observation``, its observation vector, a seeded RNG) → action."""


def evaluate(job: tuple[GymEnvSpec, str, int, EnvPolicy]) -> dict[str, float | bool]:
    """One episode of ``policy`` on the env ``spec`` (terrain ``name``) with env seed ``seed``: return, success,
    tipped, length."""
    spec, name, seed, policy = job
    env = TrackedRobotEnv(spec)
    rng = np.random.default_rng(seed)
    env.reset(seed=seed)
    rewards: list[float] = []  # one a step

    def act(obs: Observation) -> np.ndarray:
        return env.policy.command(policy(obs, env.policy.observe(obs), rng))

    def score(before: Observation, u: np.ndarray, obs: Observation) -> None:
        rewards.append(env.outcome(before, obs)[0])

    drive(env.episode, act, env.last, score)
    success, tipped = bool(env.episode.success), bool(env.episode.tipped)
    env.close()
    total = 0.0
    for reward in rewards:  # left to right: sum() compensates its rounding from Python 3.12 on
        total += reward
    return {"terrain": name, "seed": seed, "return": total, "success": success, "tipped": tipped,
            "steps": len(rewards)}


def untrusted_checkpoint(checkpoint: str | None, trusted: bool, store_root: Path) -> str | None:
    """Why ``controller.checkpoint`` may not be loaded (None: it may): loading a ppo.zip unpickles the code
    inside it, so only the project's own store (``store_root``: ``ppo.store``), or a file the user vouches for
    with ``controller.trust_checkpoint=true``, is loaded."""
    if not checkpoint or trusted:
        return None
    store = Path(store_root).resolve()
    if Path(checkpoint).resolve().is_relative_to(store):
        return None
    return (f"controller.checkpoint={checkpoint}: not in the policy store {store}, and loading a ppo.zip runs the "
            "code pickled inside it; set controller.trust_checkpoint=true only for a file you trust")


class RandomPolicy:
    """Uniform actions over the env's action box, from the episode's RNG: chance, for reading PPO against."""

    def __init__(self, space):
        self.low, self.high = space.low.astype(float), space.high.astype(float)

    def __call__(self, _last: Observation, _obs: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        return rng.uniform(self.low, self.high).astype(np.float32)


class LoadedPolicy:
    """A stored policy as an env policy (picklable: loaded once per worker process)."""

    def __init__(self, path: Path):
        self.path, self.model = path, None

    def __call__(self, _last: Observation, obs: np.ndarray, _rng: np.random.Generator) -> np.ndarray:
        from stable_baselines3 import PPO

        if self.model is None:
            self.model = PPO.load(self.path, device="cpu")
        return self.model.predict(obs, deterministic=True)[0]

    def __getstate__(self) -> dict:
        return {"path": self.path, "model": None}


class PpoController(Controller):
    """A trained policy as a controller: observation → action → u (``PolicyInterface``); the recording holds
    each cycle's action and the critic's value V(o) of the observation it acted on."""

    panels = (Panel("/ppo/action", "policy action a_t (in [-1, 1])", "ppo"),
              Panel("/ppo/value", "value V(o_t)", "ppo"))

    def __init__(self, path: Path, policy: PolicyInterface, deterministic: bool):
        from stable_baselines3 import PPO

        self.policy = policy
        try:
            self.model = PPO.load(path, device="cpu")
        except Exception as exc:
            raise InputError(f"{path}: not a readable PPO policy ({type(exc).__name__}: {first_line(exc, 120)})") \
                from None
        if self.model.observation_space.shape != self.policy.observation_space.shape:
            raise InputError(f"{path}: a policy for observations of shape {self.model.observation_space.shape}, "
                             f"this config gives {self.policy.observation_space.shape}")
        self.deterministic = deterministic
        self.observed, self.action = None, None

    @classmethod
    def from_config(cls, cfg: Mapping[str, Any]) -> "PpoController":
        """``controller=ppo``: ``controller.checkpoint``, else this config's policy store entry."""
        ctrl = cfg["controller"]
        path = Path(ctrl["checkpoint"]) if ctrl["checkpoint"] else PolicyStore.from_config(cfg).policy
        if not path.exists():
            raise InputError(f"controller.checkpoint: {path} does not exist (run stage=train_ppo first)")
        if why := untrusted_checkpoint(ctrl["checkpoint"], bool(ctrl["trust_checkpoint"]), Path(cfg["ppo"]["store"])):
            raise InputError(why)
        return cls(path, PolicyInterface(GymEnvSpec.from_config(cfg)), bool(ctrl["deterministic"]))

    def __call__(self, obs: Observation) -> np.ndarray:
        self.observed = self.policy.observe(obs)
        self.action, _ = self.model.predict(self.observed, deterministic=self.deterministic)
        return self.policy.command(self.action)

    def log(self, cols: "Columns") -> None:
        """The action this cycle's command came from and the critic's value of what the policy saw."""
        import torch

        for i, a in enumerate(np.ravel(self.action)):
            cols.scalar(f"ppo/action/a{i}", float(a))
        with torch.no_grad():
            value = self.model.policy.predict_values(self.model.policy.obs_to_tensor(self.observed)[0])
        cols.scalar("ppo/value", float(value.item()))
