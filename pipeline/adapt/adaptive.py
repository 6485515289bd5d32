"""The language-guided terrain-adaptive NMPC (Algorithm 1): the neural MPC of ``nmpc.py`` plus the
regulator. Instructions come from the episode config (``controller.guidance``): one per terrain
class under the footprint (flat / ascend / descend, ``prompt.terrain_summary``), issued at t = 0 and
whenever the class changes and persists ``hold_cycles`` cycles, never while |pitch| exceeds
``max_pitch_rad`` (mid-climb or mid-descent: the change waits until the robot levels), plus optional
timed instructions. On a new instruction the controller freezes actuation for that cycle — the last
command held, the plan shifted (``NeuralMpc.hold``) — while the guarded update is applied: the request
runs synchronously within ``llm.deadline_s``, so in simulated time a freeze lasts one cycle; λ persists
until the next instruction. ``guidance.edits: false`` keeps every instruction and freeze but asks no
regulator (an empty rule table: λ stays λ_0), the attribution row that prices the freezes alone.
"""

import json
import logging
from pathlib import Path

import numpy as np

from pipeline.adapt.prompt import terrain_summary
from pipeline.adapt.regulator import LanguageRegulator
from pipeline.adapt.specs import AdaptationSpec
from pipeline.results import Scalar, Update, answer_counts, write_updates
from pipeline.sim.episode import Observation
from pipeline.sim.loop import Controller, Panel, TunableController
from pipeline.tracking.mlflow import MlflowRun
from pipeline.tracking.rerun import Columns

log = logging.getLogger(__name__)


class AdaptiveNmpc(Controller):
    """``mpc``: the fixed NMPC (``pipeline.control.nmpc.NeuralMpc``), whose λ the regulator edits; ``spec``:
    the guidance, the prompt's terrain summary and the footprint it is read under."""

    def __init__(self, mpc: TunableController, regulator: LanguageRegulator, spec: AdaptationSpec):
        regulator.editable.check(mpc.params)
        self.mpc, self.regulator, self.spec = mpc, regulator, spec
        guidance = spec.guidance
        self.on_class, self.schedule = guidance.on_class, list(guidance.schedule)
        self.hold_cycles, self.max_pitch, self.edits = guidance.hold_cycles, guidance.max_pitch_rad, guidance.edits
        self.active_class: str | None = None
        self._candidate, self._count, self.cycle = None, 0, 0
        self.updates: list[Update] = []
        self.frozen = False  # this cycle's command was the freeze
        self.panels = (*mpc.panels, Panel("/adapt", "adaptation: prompt → answer → gate", "nmpc", "text"))

    def _instruction(self, obs: Observation, terrain_class: str) -> str | None:
        if self.active_class is not None and abs(float(obs.state[2])) > self.max_pitch:
            return None  # mid-climb or mid-descent: whatever changed waits until the robot levels
        if self.schedule and obs.t >= self.schedule[0][0]:
            return self.schedule.pop(0)[1]
        if self.active_class is None:
            self.active_class = terrain_class
            return self.on_class[terrain_class]
        if terrain_class == self.active_class:
            self._candidate, self._count = None, 0
            return None
        self._count = self._count + 1 if terrain_class == self._candidate else 1
        self._candidate = terrain_class
        if self._count < self.hold_cycles:
            return None
        self.active_class, self._candidate, self._count = terrain_class, None, 0
        return self.on_class[terrain_class]

    def __call__(self, obs: Observation) -> np.ndarray:
        s = self.spec
        terrain = terrain_summary(obs.height_sequence, s.d_m, s.track_length, s.reach, s.prompt)
        instruction = self._instruction(obs, terrain.terrain_class)
        self.cycle += 1
        self.frozen = instruction is not None
        if not self.frozen:
            return self.mpc(obs)
        if self.edits:
            params, update = self.regulator.update(instruction, obs.t, self.cycle - 1, obs.state, self.mpc.u_prev,
                                                   obs.history, terrain, self.mpc.params)
            self.mpc.set_params(params)
        else:
            update = self.regulator.unasked(instruction, obs.t, self.cycle - 1, terrain, self.mpc.params)
        self.updates.append(update)
        return self.mpc.hold()

    def log(self, cols: Columns) -> None:
        """A frozen cycle's update (the prompt's instruction and terrain context, the answer and the gate's
        outcome) and the λ now in force, else the NMPC's cycle (λ included: every cycle has its λ)."""
        if not self.frozen:
            self.mpc.log(cols)
            return
        update = self.updates[-1]
        cols.text("adapt/1_prompt", f"{update.instruction} | terrain {json.dumps(update.terrain)}")
        # not whether the answer came from the cache: a recording run and its replay give the same recording
        cols.text("adapt/2_answer", f"{update.key[:12]}: {update.response[:2000]}")
        outcome = update.error or update.gate.get("rejected") or f"applied {update.changed}"
        cols.text("adapt/3_gate", str(outcome), level="WARN" if update.error or not update.changed else "INFO")
        cols.text("nmpc/status", "frozen: λ update")
        self.mpc.log_params(cols)

    def metrics(self, out_dir: Path, run: MlflowRun) -> dict[str, Scalar]:
        """Every pass to ``adaptation.jsonl``, every λ change to MLflow (step = control cycle); the counts,
        the model and the final λ, then the NMPC's own numbers."""
        self.regulator.close()
        updates = self.updates
        run.log_artifact(write_updates(out_dir, updates))
        for u in updates:
            if u.changed:
                run.log_metrics({f"lambda.{k}": v for k, v in u.changed.items()}, step=u.cycle)
        # how many answers came from the cache is bookkeeping, not a result: a first run records, a second replays
        run.set_tags({"llm.cache_hits": sum(u.cached for u in updates), "llm.model": self.regulator.model})
        final = self.regulator.editable.values(self.mpc.params)
        counts = answer_counts(updates)
        if errors := counts["errors"]:  # a 401 or a server down: the episode ran, but not as the method it is labelled
            log.warning("%d of %d regulator passes failed (λ_{t−1} kept): this episode is marked adapt_degraded "
                        "and the comparison leaves it out", errors, len(updates))
            run.set_tags({"adapt_degraded": "true"})
        return {"adapt_instructions": counts["asked"], "adapt_applied": counts["applied"],
                "adapt_rejected": counts["rejected"], "adapt_errors": errors,
                **({"adapt_degraded": True} if errors else {}), "adapt_dropped_keys": counts["dropped"],
                "llm_model": self.regulator.model,
                **{f"lambda_final.{n}": v for n, v in final.items()}, **self.mpc.metrics(out_dir, run)}
