"""Language-guided adaptation declared before it runs (Sec. III-D, Algorithm 1): when instructions are
issued (``GuidanceSpec``), how M_t is summarised for the prompt (``PromptSpec``), which λ the regulator
may edit and how far (``EditableSet``, the gate), and the footprint the terrain class is read under; the
LLM behind eq. 15b (``LlmSpec``: provider, sampling, the call's limits, its cache and a managed local
server). ``stages/`` builds them from the config once; the controller, the regulator, the clients and the
server read no config.
"""

import hashlib
import json
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, OmegaConf

from pipeline.adapt.choices import GROUPS, OPTIONS, ChoiceSet
from pipeline.adapt.completion import SAMPLING_KEYS
from pipeline.adapt.gate import EditableSet
from pipeline.errors import ConfigError
from pipeline.params import NmpcParams

PROVIDERS = ("dashscope", "openai", "rules", "local")  # ``clients.CLIENTS`` and the fine-tuned ``local`` model
TASKS = ("edit", "choices")  # llm.task: numeric edits of λ (the paper's), or a choice per group (choices.py)
DECODES = ("generate", "score")  # llm.decode (choices): the model writes its answer, or every candidate is scored

CLASSES = ("flat", "ascend", "descend")  # the terrain classes an instruction is issued for
PREFERENCES = ("hurry", "fragile", "level", "energy")  # the operator preferences a fine-tuned model learns
KINDS = (*CLASSES, *PREFERENCES, "none")  # the kinds of training phrase (``llm.finetune.phrases``)
MIX = ("class", "preference", "combined", "none")  # the four parts of its training set


@dataclass(frozen=True)
class PromptSpec:
    """The terrain summary of M_t (eq. 15a): height changes below ``edge_tolerance`` (m) between
    neighbouring bins are flat; the profile under the footprint every ``profile_stride`` bins."""

    edge_tolerance: float
    profile_stride: int

    @classmethod
    def from_config(cls, prompt: DictConfig) -> "PromptSpec":
        """``prompt``: ``adapt.prompt``."""
        spec = cls(float(prompt.edge_tolerance), int(prompt.profile_stride))
        if spec.edge_tolerance < 0 or spec.profile_stride < 1:
            raise ConfigError(f"adapt.prompt: edge_tolerance={spec.edge_tolerance} must be ≥ 0 and "
                              f"profile_stride={spec.profile_stride} ≥ 1")
        return spec


@dataclass(frozen=True)
class GuidanceSpec:
    """The operator's instructions: one per terrain class (``on_class``, followed by the operator's
    ``preference`` where one is chosen), issued at t = 0 and when a new class persists ``hold_cycles``
    cycles, never while |pitch| > ``max_pitch_rad``; timed extras (``schedule``: (t, text), sorted);
    ``edits: false`` issues them without asking the regulator."""

    on_class: dict[str, str]
    schedule: tuple[tuple[float, str], ...]
    hold_cycles: int
    max_pitch_rad: float
    edits: bool

    @classmethod
    def from_config(cls, guidance: DictConfig) -> "GuidanceSpec":
        """``guidance``: ``controller.guidance``."""
        missing = set(CLASSES) - set(guidance.on_class)
        if missing:
            raise ConfigError(f"controller.guidance.on_class: no instruction for {sorted(missing)}")
        preference = guidance.get("preference")
        if preference is not None and preference not in guidance.preferences:
            raise ConfigError(f"controller.guidance.preference={preference!r}: one of "
                              f"{', '.join(guidance.preferences)} (controller.guidance.preferences) or null")
        extra = f" {guidance.preferences[preference]}" if preference is not None else ""
        return cls({c: f"{guidance.on_class[c]}{extra}" for c in CLASSES},
                   tuple(sorted((float(e.at_s), str(e.text)) for e in guidance.schedule)),
                   int(guidance.hold_cycles), float(guidance.max_pitch_rad), bool(guidance.edits))


@dataclass(frozen=True)
class AdaptationSpec:
    """The adaptive NMPC's side of Algorithm 1: guidance, the prompt's terrain summary, the editable set S
    with the gate, the ``choices`` task's λ per choice around λ_0, and the footprint: the height sequence's
    spacing ``d_m``, the track length and the reach either side of the centre (half the wheel base plus a
    flipper)."""

    guidance: GuidanceSpec
    prompt: PromptSpec
    editable: EditableSet
    choices: ChoiceSet
    d_m: float
    track_length: float
    reach: float

    @classmethod
    def from_config(cls, cfg: DictConfig) -> "AdaptationSpec":
        """``cfg``: the composed config (``controller.guidance``, ``adapt``, ``sim.sensing``, ``robot``)."""
        robot, editable = cfg.robot, EditableSet.from_config(cfg.adapt)
        return cls(GuidanceSpec.from_config(cfg.controller.guidance), PromptSpec.from_config(cfg.adapt.prompt),
                   editable, ChoiceSet.from_config(cfg.adapt.choices, editable, NmpcParams.from_config(
                       cfg.controller.params)), float(cfg.sim.sensing.d_m), float(robot.track.wheel_base),
                   float(robot.track.wheel_base) / 2 + float(robot.flipper.length))


def _plain(node: Any) -> Any:
    return OmegaConf.to_container(node, resolve=True) if OmegaConf.is_config(node) else node


@dataclass(frozen=True)
class ServerSpec:
    """A managed ``llama_cpp.server`` (``server.py``): which interpreter runs which module on which model
    file (``model_path``, or ``model_file`` inside the package ``model_package``), the model file's pinned
    SHA-256, the port (0: a free one), how long it may take to start and to stop, and its arguments."""

    python: str | None
    module: str
    model_package: str
    model_file: str
    model_path: str | None
    sha256: str | None
    port: int
    startup_timeout_s: float
    stop_timeout_s: float
    args: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def from_config(cls, server: DictConfig) -> "ServerSpec":
        """``server``: ``llm.server``."""
        get = server.get
        return cls(str(get("python")) if get("python") else None, str(server.module), str(get("model_package", "")),
                   str(get("model_file", "")), str(get("model_path")) if get("model_path") else None,
                   str(get("sha256")) if get("sha256") else None, int(get("port", 0)),
                   float(server.startup_timeout_s), float(server.stop_timeout_s), dict(_plain(get("args")) or {}))


@dataclass(frozen=True)
class FinetuneSpec:
    """``llm.finetune``: the base GGUF (found as ``llm=smollm2``'s server finds it), the store, the recorded
    contexts, how many examples of each part (``mix``), the optimisation and the label table with its phrases."""

    base: ServerSpec
    store: Path
    contexts: Path
    mix: dict[str, int]
    epochs: int
    batch_size: int
    lr: float
    seed: int
    threads: int
    labels: dict[str, dict[str, str]]
    phrases: dict[str, tuple[str, ...]]

    @classmethod
    def from_config(cls, ft: DictConfig) -> "FinetuneSpec":
        """``ft``: ``llm.finetune``."""
        plain = OmegaConf.to_container(ft, resolve=True)
        for name in ("labels", "phrases"):
            if set(plain[name]) != set(KINDS):
                raise ConfigError(f"llm.finetune.{name}: one entry per kind ({', '.join(KINDS)})")
        for kind, label in plain["labels"].items():
            if bad := {g: o for g, o in label.items() if g not in GROUPS or o not in OPTIONS}:
                raise ConfigError(f"llm.finetune.labels.{kind}: {bad} (groups {', '.join(GROUPS)}; "
                                  f"options {', '.join(OPTIONS)})")
        if set(plain["mix"]) != set(MIX) or min(plain["mix"].values()) < 0:
            raise ConfigError(f"llm.finetune.mix: a count ≥ 0 for each of {', '.join(MIX)}")
        base = plain["base"]  # where the GGUF is found, as a server of llm=smollm2 finds it (server.probe)
        server = ServerSpec(str(base["python"]), "llama_cpp.server", str(base["model_package"]),
                            str(base["model_file"]), None, str(base["sha256"]), 0, 0.0, 0.0)
        return cls(server, Path(plain["store"]), Path(plain["contexts"]),
                   {k: int(plain["mix"][k]) for k in MIX}, int(plain["epochs"]), int(plain["batch_size"]),
                   float(plain["lr"]), int(plain["seed"]), int(plain["threads"]),
                   {k: dict(v) for k, v in plain["labels"].items()},
                   {k: tuple(v) for k, v in plain["phrases"].items()})

    def key(self) -> str:
        """The hash of what makes the weights: the base file, the data, the optimisation (not the store)."""
        if not self.contexts.is_file():
            raise ConfigError(f"llm.finetune.contexts: no file at {self.contexts} (committed as "
                              "data/llm/train_contexts.json; paths.root must hold the checkout's data/)")
        doc = {k: v for k, v in asdict(self).items() if k not in ("store", "base", "contexts")}
        doc |= {"base_sha256": self.base.sha256, "contexts": json.loads(self.contexts.read_text())}
        return hashlib.sha256(json.dumps(doc, sort_keys=True, default=str).encode()).hexdigest()

    @property
    def entry(self) -> Path:
        return self.store / self.key()[:16]


@dataclass(frozen=True)
class CacheSpec:
    """Where answers are looked up and how (``cache.py``): the local store, the mode, the committed records."""

    dir: Path
    mode: str
    records: Path

    @classmethod
    def from_config(cls, cache: DictConfig) -> "CacheSpec":
        """``cache``: ``llm.cache``."""
        return cls(Path(cache.dir), str(cache.mode), Path(cache.records))


@dataclass(frozen=True)
class LlmSpec:
    """The regulator's LLM (eq. 15b): the provider and model, where its key lives (an environment variable's
    name, never the key), its URL, the task (``edit``: numbers, in the prompt ``template``; ``choices``: a
    word per group, ``shots`` worked examples first, taken in order from the ``exemplars`` file, after the
    task's system message unless ``system_message`` is false; ``decode``: the answer generated, or chosen by
    the log-likelihood of each candidate, calibrated against the instruction ``calibrate`` where one is given),
    whether the answer's JSON Schema is sent, the
    sampling settings that reach the provider and the cache key, the per-attempt timeout, retries with
    backoff and the overall deadline, the rule table (``rules`` only), a managed local server, the
    fine-tuning that makes a ``local`` model's weights, and the cache."""

    provider: str
    model: str
    api_key_env: str | None
    base_url: str | None
    task: str
    template: str
    shots: int
    exemplars: Path | None
    system_message: bool
    decode: str
    calibrate: str | None
    schema: bool
    sampling: dict[str, Any]
    timeout_s: float
    max_retries: int
    backoff_s: float
    deadline_s: float
    cache: CacheSpec
    rules: tuple[dict, ...] = ()
    server: ServerSpec | None = None
    finetune: FinetuneSpec | None = None

    @classmethod
    def from_config(cls, llm: DictConfig) -> "LlmSpec":
        """``llm``: the ``llm`` group."""
        if llm.provider not in PROVIDERS:
            raise ConfigError(f"llm.provider={llm.provider!r}: one of {', '.join(PROVIDERS)}")
        sampling = dict(_plain(llm.get("sampling")) or {})
        unknown = set(sampling) - set(SAMPLING_KEYS)
        if unknown:
            raise ConfigError(f"llm.sampling: {sorted(unknown)} not allowed (allowed: {', '.join(SAMPLING_KEYS)})")
        task, shots = str(llm.get("task", "edit")), int(llm.get("shots", 0))
        if task not in TASKS:
            raise ConfigError(f"llm.task={task!r}: one of {', '.join(TASKS)}")
        if shots < 0 or (shots and task != "choices"):
            raise ConfigError(f"llm.shots={shots}: worked examples are a choices task's (llm.task=choices), ≥ 0")
        decode, calibrate = str(llm.get("decode", "generate")), llm.get("calibrate")
        if decode not in DECODES or (decode == "score" and task != "choices"):
            raise ConfigError(f"llm.decode={decode!r}: one of {', '.join(DECODES)}; score is the choices task's")
        chat_format = (_plain(llm.server.get("args")) or {}).get("chat_format") if llm.get("server") else None
        if decode == "score" and (llm.provider != "openai" or chat_format not in (None, "chatml")):
            raise ConfigError(f"llm.decode=score: scores on a llama.cpp server with the chatml chat format "
                              f"(llm.provider=openai, llm.server.args.chat_format=chatml), not provider "
                              f"{llm.provider} with chat format {chat_format}")
        if calibrate is not None and decode != "score":
            raise ConfigError(f"llm.calibrate={calibrate!r}: calibration is of scores (llm.decode=score)")
        if llm.provider == "local" and not llm.get("finetune"):
            raise ConfigError("llm.provider=local answers from fine-tuned weights: llm.finetune is missing")
        if shots and not llm.get("exemplars"):
            raise ConfigError(f"llm.shots={shots}: llm.exemplars names no file to take them from")
        rules = tuple(_plain(llm.get("rules")) or ())
        for i, rule in enumerate(rules):
            missing = {"name", "terrain", "edits"} - set(rule)
            if missing:
                raise ConfigError(f"llm.rules[{i}]: missing {sorted(missing)}")
        return cls(str(llm.provider), str(llm.model), str(llm.api_key_env) if llm.get("api_key_env") else None,
                   str(llm.base_url) if llm.get("base_url") else None, task, str(llm.get("template", "full")),
                   shots, Path(llm.exemplars) if llm.get("exemplars") else None,
                   bool(llm.get("system_message", True)), decode, None if calibrate is None else str(calibrate),
                   bool(llm.get("schema", False)), sampling,
                   float(llm.timeout_s), int(llm.max_retries), float(llm.backoff_s), float(llm.deadline_s),
                   CacheSpec.from_config(llm.cache), rules,
                   ServerSpec.from_config(llm.server) if llm.get("server") else None,
                   FinetuneSpec.from_config(llm.finetune) if llm.get("finetune") else None)

    def at(self, base_url: str) -> "LlmSpec":
        """The same LLM behind another URL (a managed server's, once it listens)."""
        return replace(self, base_url=base_url)
