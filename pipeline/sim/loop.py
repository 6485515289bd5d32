"""Algorithm 1's while loop, written once: command → step → report, until the goal, a tip-over or the
timeout ends the episode (or ``max_steps``). Every episode runs through it: the stages' episodes,
data generation, the benchmarks and the tests.

A controller of a stage's episode is a ``Controller``: ``__call__`` (observation → command), ``log``
(what it did this cycle, into the episode's Rerun recording), ``panels`` (the views of what it logs, in the
recording's layout) and ``metrics`` (its own numbers for metrics.json, and its artifacts in the job folder
and MLflow run). The loop never asks which kind it is.
A ``TunableController`` is one whose λ an outer loop edits between cycles (the adaptive NMPC's inner NMPC).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from pipeline.params import NmpcParams
from pipeline.sim.episode import Episode, Observation

if TYPE_CHECKING:  # the Rerun SDK loads with the recording, not with every episode loop (datagen's)
    from pipeline.tracking.rerun import Columns


@dataclass(frozen=True)
class Panel:
    """One view of a controller's own entities in the episode's Rerun layout: a time series (``series``) or
    a text log (``text``) of everything under ``origin``, in the layout's column ``column``."""

    origin: str
    name: str
    column: str
    kind: str = "series"


class Controller:
    """The interface, with the defaults of a controller that adds nothing to the recording or metrics."""

    panels: tuple[Panel, ...] = ()

    def __call__(self, obs: Observation) -> np.ndarray:
        raise NotImplementedError

    def log(self, cols: Columns) -> None:
        """This cycle's own entities in the recording; none by default."""

    def metrics(self, out_dir: Path, run: Any) -> dict[str, Any]:
        """Its numbers at the end of the episode (and its artifacts under ``out_dir``/``run``); none by default."""
        return {}


class TunableController(Protocol):
    """A ``Controller`` with λ (Algorithm 1): ``params`` in force, ``set_params`` for a guarded update,
    ``hold`` for the frozen cycle it is applied in, ``u_prev`` the command in force (for the prompt) and
    ``log_params`` to record λ on a cycle it did not solve."""

    params: NmpcParams
    u_prev: np.ndarray
    panels: tuple[Panel, ...]

    def __call__(self, obs: Observation) -> np.ndarray: ...

    def set_params(self, params: NmpcParams) -> None: ...

    def hold(self) -> np.ndarray: ...

    def log(self, cols: Columns) -> None: ...

    def log_params(self, cols: Columns) -> None: ...

    def metrics(self, out_dir: Path, run: Any) -> dict[str, Any]: ...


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
