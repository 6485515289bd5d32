"""Algorithm 1's while loop, written once: command → step → report, until the goal, a tip-over or the
timeout ends the episode (or ``max_steps``). Every episode runs through it: the stages' episodes,
data generation, the benchmarks and the tests.

A controller of a stage's episode is a ``Controller``: ``__call__`` (observation → command), ``log``
(what it did this cycle, into the episode's Rerun recording) and ``metrics`` (its own numbers for
metrics.json, and its artifacts in the job folder and MLflow run). The loop never asks which kind it is.
"""

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.sim.episode import Episode, Observation


class Controller:
    """The interface, with the defaults of a controller that adds nothing to the recording or metrics."""

    def __call__(self, obs: Observation) -> np.ndarray:
        raise NotImplementedError

    def log(self, cols: Any) -> None:
        """This cycle's own entities in the recording (``tracking.rerun.Columns``); none by default."""

    def metrics(self, out_dir: Path, run: Any) -> dict[str, Any]:
        """Its numbers at the end of the episode (and its artifacts under ``out_dir``/``run``); none by default."""
        return {}


Command = Callable[[Observation], np.ndarray]
StepHook = Callable[[Observation, np.ndarray, Observation], None]


def drive(episode: Episode, controller: Command, obs: Observation, on_step: StepHook | None = None,
          max_steps: int | None = None) -> Observation:
    """From ``obs`` (what ``episode.reset()`` returned): u = controller(obs), step, then ``on_step(obs, u,
    next obs)``; returns the last observation."""
    steps = 0
    while not episode.done and (max_steps is None or steps < max_steps):
        u = controller(obs)
        nxt = episode.step(u)
        if on_step is not None:
            on_step(obs, u, nxt)
        obs, steps = nxt, steps + 1
    return obs
