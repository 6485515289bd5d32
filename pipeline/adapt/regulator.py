"""Algorithm 1, steps 5–7: a new instruction → Q_t (eq. 15a) → LLM through the cache → λ̃_t (eq. 15b)
→ guarded update (eqs. 16–19). Transport failures and unusable answers keep λ_{t−1}; a replay miss
or a missing key is a configuration error and stops the run."""

import logging
from pathlib import Path

import numpy as np

from pipeline.adapt.cache import LlmCache
from pipeline.adapt.choices import ChoiceSet, decide, parse_scores
from pipeline.adapt.choices import parse as parse_choices
from pipeline.adapt.clients import CLIENTS, RulesClient, complete, model_id
from pipeline.adapt.completion import SCORE_SUFFIX, Client, Completion, LlmError, LlmRequest
from pipeline.adapt.gate import EditableSet, extract_edits, guarded_update, has_json_object
from pipeline.adapt.labelled import read_labelled
from pipeline.adapt.prompt import (
    CHOICES_BARE_VERSION,
    CHOICES_VERSION,
    TEMPLATES,
    TerrainSummary,
    build_messages,
    choices_context,
    choices_messages,
    system_message,
)
from pipeline.adapt.specs import LlmSpec
from pipeline.errors import ConfigError
from pipeline.params import NmpcParams
from pipeline.results import Update

log = logging.getLogger(__name__)


def make_client(llm: LlmSpec, log_dir: Path | None = None, choices: ChoiceSet | None = None) -> Client:
    """The provider's client; with ``llm.server``, a managed local server first (its log in ``log_dir``,
    default the working directory). The rule table answers the choices task through ``choices``; a ``local``
    model from its fine-tuned weights, in-process."""
    if llm.provider == "local":
        from pipeline.adapt.finetune import LocalModelClient  # torch and transformers: a recording run only

        return LocalModelClient(model_id(llm), llm.finetune)
    if llm.server is not None:
        from pipeline.adapt.server import ManagedClient  # only a recording run starts a server

        return ManagedClient(llm, log_dir or Path.cwd())
    return RulesClient(llm, choices) if llm.provider == "rules" else CLIENTS[llm.provider](llm)


class LanguageRegulator:
    """``control_dt`` and ``terminal_scale``: the controller's cycle and W_e, as the prompt states them;
    ``log_dir``: where a managed local server writes its log (the job folder).

    ``llm.task`` is the answer's form: ``edit`` (numbers, in the prompt ``llm.template``, ``full`` by
    default) or ``choices`` (a word per group of ``choices``, after ``llm.shots`` worked examples), generated
    or (``llm.decode=score``) chosen by each candidate's log-likelihood, calibrated against ``llm.calibrate``.
    ``llm.schema: true`` sends the answer's JSON Schema as ``response_format`` (a grammar on a llama.cpp
    server), which reaches the cache key with the other sampling settings."""

    def __init__(self, llm: LlmSpec, editable: EditableSet, choices: ChoiceSet, control_dt: float,
                 terminal_scale: float, log_dir: Path | None = None):
        self.llm, self.editable, self.choices, self.log_dir = llm, editable, choices, log_dir
        self.system = system_message(control_dt, terminal_scale)
        self.template = llm.template  # an unknown one: build_messages' ConfigError at t = 0
        self.model, self.sampling = model_id(llm, choices), dict(llm.sampling)
        if llm.schema:
            schema = choices.json_schema() if llm.task == "choices" else editable.json_schema()
            self.sampling["response_format"] = {"type": "json_object", "schema": schema}
        self.examples = []
        if llm.shots:
            worked = read_labelled(llm.exemplars, complete=True)
            if len(worked) < llm.shots:
                raise ConfigError(f"llm.shots={llm.shots}: {llm.exemplars} holds {len(worked)} worked examples")
            self.examples = [(w.context, self.now(w.context["active_parameters"]), w.expect)
                             for w in worked[:llm.shots]]
        self.cache = LlmCache(llm.cache.dir, llm.cache.mode, llm.cache.records)
        self._client: Client | None = None  # built on the first miss: replay needs no key, no SDK, no server

    def close(self) -> None:
        """The cache, and the client's local server if it started one."""
        self.cache.close()
        if self._client is not None and hasattr(self._client, "close"):
            self._client.close()
        self._client = None

    def _call(self, request: LlmRequest):
        if self._client is None:
            self._client = make_client(self.llm, self.log_dir, self.choices)
        return complete(self._client, request, self.llm)

    def now(self, active: dict[str, float]) -> dict[str, str]:
        """λ_{t−1} as the choices it stands for (what the choices prompt shows as the current setting)."""
        return self.choices.of_edits(active)

    def choices_request(self, context: dict) -> LlmRequest:
        """The choices task's request for ``context`` (``prompt.choices_context``), worked examples first."""
        system = self.llm.system_message
        messages = choices_messages(context, self.now(context["active_parameters"]), self.examples, system)
        return LlmRequest(self.llm.provider, self.model, CHOICES_VERSION if system else CHOICES_BARE_VERSION,
                          messages, self.sampling)

    def choices_requests(self, context: dict) -> list[LlmRequest]:
        """What one choices answer asks: the question (``choices_request``), or with ``llm.decode=score`` the
        scoring of it and, with ``llm.calibrate``, of the same context under the content-free instruction."""
        question = self.choices_request(context)
        if self.llm.decode == "generate":
            return [question]
        calibration = [] if self.llm.calibrate is None else [
            self.choices_request({**context, "instruction": self.llm.calibrate})]
        return [LlmRequest(r.provider, r.model, r.template_version + SCORE_SUFFIX, r.messages,
                           {"temperature": 0, "max_tokens": 1}) for r in (question, *calibration)]

    def choose(self, completions: list[Completion]) -> tuple[dict[str, str] | None, str | None]:
        """(the answer, None) from the completions of ``choices_requests``, or (None, what is wrong)."""
        if self.llm.decode == "generate":
            return parse_choices(completions[0].text)
        scores = [parse_scores(c.text) for c in completions]
        if None in scores:
            return None, "a scoring answer is not {group: {option: log-likelihood}}"
        return decide(scores[0], scores[1] if len(scores) > 1 else None), None

    def ask(self, request: LlmRequest) -> tuple[Completion, str, bool]:
        """(completion, key, from the cache) through the cache; an ``LlmError`` when there is no answer."""
        return self.cache.complete(request, lambda: self._call(request), has_json_object)

    def unasked(self, instruction: str, t: float, cycle: int, terrain: TerrainSummary, params: NmpcParams) -> Update:
        """An instruction the regulator is not asked about (``guidance.edits: false``): λ_{t−1} kept."""
        before = self.editable.values(params)
        return Update(t, cycle, instruction, terrain.as_dict(), before=before, after=before)

    def update(self, instruction: str, t: float, cycle: int, state: np.ndarray, u: np.ndarray, history: np.ndarray,
               terrain: TerrainSummary, params: NmpcParams) -> tuple[NmpcParams, Update]:
        before = self.editable.values(params)
        record = Update(t, cycle, instruction, terrain.as_dict(), before=before, after=before)
        if self.llm.task == "choices":
            requests = self.choices_requests(choices_context(instruction, terrain.as_dict(), state, u, before))
        else:
            messages = build_messages(self.system, instruction, state, u, history, terrain, params, self.editable,
                                      self.template)
            requests = [LlmRequest(self.llm.provider, self.model, TEMPLATES[self.template], messages, self.sampling)]
        try:
            asked = [self.ask(request) for request in requests]
        except LlmError as exc:
            record.error = str(exc)
            log.warning("LLM update at t=%.1f s failed, λ kept: %s", t, exc)
            return params, record
        (completion, record.key, record.cached), *calibration = asked
        record.calibration_key = calibration[0][1] if calibration else ""
        record.response = completion.text
        if self.llm.task == "choices":
            answer, why = self.choose([c for c, *_ in asked])
            record.edits, record.dropped = (self.choices.edits(answer), []) if answer else ({}, [("*", why)])
        else:
            record.edits, record.dropped = extract_edits(completion.text, self.editable)
        for key, why in record.dropped:
            log.info("LLM edit %s dropped: %s", key, why)
        new, record.gate = guarded_update(params, record.edits, self.editable)
        record.after = self.editable.values(new)
        if record.gate["rejected"]:
            log.warning("guarded update at t=%.1f s rejected, λ kept: %s", t, record.gate["rejected"])
        return new, record
