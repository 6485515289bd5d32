"""Algorithm 1, steps 5–7: a new instruction → Q_t (eq. 15a) → LLM through the cache → λ̃_t (eq. 15b)
→ guarded update (eqs. 16–19). Transport failures and unusable answers keep λ_{t−1}; a replay miss
or a missing key is a configuration error and stops the run."""

import logging
from pathlib import Path

import numpy as np

from pipeline.adapt.cache import LlmCache
from pipeline.adapt.clients import CLIENTS, complete, model_id
from pipeline.adapt.completion import Client, LlmError, LlmRequest
from pipeline.adapt.gate import EditableSet, extract_edits, guarded_update, has_json_object
from pipeline.adapt.prompt import TEMPLATES, TerrainSummary, build_messages, system_message
from pipeline.adapt.specs import LlmSpec
from pipeline.params import NmpcParams
from pipeline.results import Update

log = logging.getLogger(__name__)


def make_client(llm: LlmSpec, log_dir: Path | None = None) -> Client:
    """The provider's client; with ``llm.server``, a managed local server first (its log in ``log_dir``,
    default the working directory)."""
    if llm.server is not None:
        from pipeline.adapt.server import ManagedClient  # only a recording run starts a server

        return ManagedClient(llm, log_dir or Path.cwd())
    return CLIENTS[llm.provider](llm)


class LanguageRegulator:
    """``control_dt`` and ``terminal_scale``: the controller's cycle and W_e, as the prompt states them;
    ``log_dir``: where a managed local server writes its log (the job folder).

    ``llm.template`` picks the prompt (``full`` by default); ``llm.schema: true`` sends the editable set's
    JSON Schema as ``response_format``, which reaches the cache key with the other sampling settings."""

    def __init__(self, llm: LlmSpec, editable: EditableSet, control_dt: float, terminal_scale: float,
                 log_dir: Path | None = None):
        self.llm, self.editable, self.log_dir = llm, editable, log_dir
        self.system = system_message(control_dt, terminal_scale)
        self.template = llm.template  # an unknown one: build_messages' ConfigError at t = 0
        self.model, self.sampling = model_id(llm), dict(llm.sampling)
        if llm.schema:
            self.sampling["response_format"] = {"type": "json_object", "schema": self.editable.json_schema()}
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
            self._client = make_client(self.llm, self.log_dir)
        return complete(self._client, request, self.llm)

    def unasked(self, instruction: str, t: float, cycle: int, terrain: TerrainSummary, params: NmpcParams) -> Update:
        """An instruction the regulator is not asked about (``guidance.edits: false``): λ_{t−1} kept."""
        before = self.editable.values(params)
        return Update(t, cycle, instruction, terrain.as_dict(), before=before, after=before)

    def update(self, instruction: str, t: float, cycle: int, state: np.ndarray, u: np.ndarray, history: np.ndarray,
               terrain: TerrainSummary, params: NmpcParams) -> tuple[NmpcParams, Update]:
        before = self.editable.values(params)
        record = Update(t, cycle, instruction, terrain.as_dict(), before=before, after=before)
        messages = build_messages(self.system, instruction, state, u, history, terrain, params, self.editable,
                                  self.template)
        request = LlmRequest(self.llm.provider, self.model, TEMPLATES[self.template], messages, self.sampling)
        try:
            completion, record.key, record.cached = self.cache.complete(request, lambda: self._call(request),
                                                                        has_json_object)
        except LlmError as exc:
            record.error = str(exc)
            log.warning("LLM update at t=%.1f s failed, λ kept: %s", t, exc)
            return params, record
        record.response = completion.text
        record.edits, record.dropped = extract_edits(completion.text, self.editable)
        for key, why in record.dropped:
            log.info("LLM edit %s dropped: %s", key, why)
        new, record.gate = guarded_update(params, record.edits, self.editable)
        record.after = self.editable.values(new)
        if record.gate["rejected"]:
            log.warning("guarded update at t=%.1f s rejected, λ kept: %s", t, record.gate["rejected"])
        return new, record
