"""bench=llm_eval: the ``choices`` task scored offline on a labelled set, before any episode.

Every answerer of ``bench.answerers`` (an ``llm`` config and overrides: the rule table, SmolLM2 at 0 and 4
shots, ...) answers every item of ``bench.set`` (``adapt/labelled.py``) three times, through the cache of
``bench.records``: with its instruction, with the instruction of another item (a seeded derangement: the
shuffled-instruction control) and with the content-free instruction ``bench.content_free``. An answer is
*valid* when it parses (``choices.parse``); a group is *right* when the item labels it (not null) and the
answer matches; a wrong or invalid answer counts as wrong. Reported per answerer: the valid rate; accuracy
per group, overall (labelled cells) and per kind of item (the id's prefix); the same accuracy under both
controls; how often the answer changes when only the instruction does; the distinct answers; median latency
and prompt and generated tokens as recorded. "Always default" is scored beside them as the baseline a model
that ignores its input reaches, and the best language-model setting is held against ``TARGETS`` (``best``).
An answerer with ``llm.decode=score`` answers through its scoring requests (``choices_requests``); the latency
reported is its question's, a calibration being one per context. In ``replay`` mode every answer must be
recorded: the missing ones are named in one line before anything is asked; ``record`` asks for them and writes
the records this set used.
"""

import json
from collections import Counter
from pathlib import Path

import numpy as np
from omegaconf import DictConfig, OmegaConf, open_dict

from pipeline import CONF_DIR
from pipeline.adapt.cache import request_key
from pipeline.adapt.choices import GROUPS
from pipeline.adapt.labelled import LabelledItem, read_labelled
from pipeline.adapt.regulator import LanguageRegulator
from pipeline.adapt.specs import AdaptationSpec, LlmSpec
from pipeline.errors import ConfigError, InputError
from pipeline.progress import Progress
from pipeline.results import write_text

Row = tuple[str, float | int | str, str]
CONDITIONS = ("instruction", "shuffled", "content_free")
# The bar for a language model's best setting (#30): valid, accurate, and reading the words: its accuracy
# under the shuffled-instruction control at least ``shuffled_gap`` below its own.
TARGETS = {"valid_rate": 0.98, "accuracy": 0.80, "shuffled_gap": 0.25}


def answerer_spec(cfg: DictConfig, name: str, answerer: DictConfig) -> LlmSpec:
    """The LLM spec of one answerer: ``conf/llm/<answerer.llm>.yaml`` with its overrides, the choices task,
    the job's cache mode and store (``llm.cache``) and the bench's records folder."""
    path = CONF_DIR / "llm" / f"{answerer.llm}.yaml"
    if not path.exists():
        raise ConfigError(f"bench.answerers.{name}.llm={answerer.llm!r}: no {path}")
    job = cfg.copy()
    with open_dict(job):
        job.llm = OmegaConf.merge(OmegaConf.load(path), answerer.get("overrides") or {},
                                  {"task": "choices", "cache": {"mode": cfg.llm.cache.mode, "dir": cfg.llm.cache.dir,
                                                                "records": cfg.bench.records}})
    return LlmSpec.from_config(job.llm)


def derangement(n: int, seed: int) -> np.ndarray:
    """A seeded permutation of n items that leaves none in place (the shuffled-instruction control)."""
    rng = np.random.default_rng(seed)
    while True:
        perm = rng.permutation(n)
        if n < 2 or not np.any(perm == np.arange(n)):
            return perm


def condition_contexts(items: list[LabelledItem], seed: int, content_free: str) -> dict[str, list[dict]]:
    """Per condition, each item's context with its instruction, another item's, or the content-free one."""
    perm = derangement(len(items), seed)
    return {"instruction": [i.context for i in items],
            "shuffled": [{**i.context, "instruction": items[j].instruction} for i, j in zip(items, perm, strict=True)],
            "content_free": [{**i.context, "instruction": content_free} for i in items]}


def kind(item_id: str) -> str:
    return item_id.rsplit("-", 1)[0]


def score(items: list[LabelledItem], answers: list[dict[str, str] | None]) -> dict:
    """Accuracy per group, overall (labelled cells) and per kind of item; wrong or invalid answers count wrong."""
    cells = [(item, g, a is not None and a[g] == item.expect[g])
             for item, a in zip(items, answers, strict=True) for g in GROUPS if item.expect[g] is not None]
    by_kind: dict[str, list[bool]] = {}
    for item, _, right in cells:
        by_kind.setdefault(kind(item.id), []).append(right)
    return {"accuracy": float(np.mean([r for *_, r in cells])),
            "accuracy_per_group": {g: float(np.mean([r for _, h, r in cells if h == g])) for g in GROUPS},
            "accuracy_per_kind": {k: float(np.mean(v)) for k, v in sorted(by_kind.items())},
            "labelled_cells": len(cells)}


def evaluate(regulator: LanguageRegulator, name: str, items: list[LabelledItem],
             contexts: dict[str, list[dict]]) -> dict:
    """One answerer on every item under every condition."""
    requests = {c: [regulator.choices_requests(x) for x in contexts[c]] for c in CONDITIONS}
    if regulator.cache.mode == "replay":
        missing = [(c, items[k].id, request_key(r)) for c in CONDITIONS for k, rs in enumerate(requests[c])
                   for r in rs if regulator.cache.get(request_key(r)) is None]
        if missing:
            total = sum(len(rs) for per_item in requests.values() for rs in per_item)
            c, item, key = missing[0]
            raise InputError(f"bench=llm_eval: {len(missing)} of {total} requests of {name} are not recorded in "
                             f"{regulator.llm.cache.records} (first: item {item}, {c}, key {key}); "
                             "record them with llm.cache.mode=record")
    llm = regulator.llm
    out: dict = {"model": regulator.model, "provider": llm.provider, "shots": llm.shots, "decode": llm.decode,
                 "calibrate": llm.calibrate, "items": len(items)}
    answers: dict[str, list[dict[str, str] | None]] = {}
    calls, keys = [], []
    with Progress(len(items) * len(CONDITIONS), f"llm_eval {name}", "answer") as progress:
        for c in CONDITIONS:
            answers[c] = []
            for item, rs in zip(items, requests[c], strict=True):
                asked = [regulator.ask(r) for r in rs]
                progress.update()
                answers[c].append(regulator.choose([completion for completion, *_ in asked])[0])
                keys += [key for _, key, _ in asked]
                # the question's call (a calibration is one per context, shared); its latency rounded as a
                # record stores it: a recording run and its replay report the same
                completion, key, _ = asked[0]
                calls.append({"condition": c, "id": item.id, "key": key,
                              "latency_s": round(completion.latency_s, 4), **completion.usage})
    if regulator.cache.mode in ("record", "refresh"):  # the answers this set used, as committed records
        regulator.cache.export(keys=keys)
    given = answers["instruction"]
    out["valid_rate"] = float(np.mean([a is not None for c in CONDITIONS for a in answers[c]]))
    out |= score(items, given)
    out["shuffled_accuracy"] = score(items, answers["shuffled"])["accuracy"]
    out["content_free_accuracy"] = score(items, answers["content_free"])["accuracy"]
    out["changes_with_instruction"] = float(np.mean([a != b for a, b in zip(given, answers["shuffled"], strict=True)]))
    out["distinct_answers"] = len({json.dumps(a, sort_keys=True) for a in given})
    out["most_common_answer"] = Counter(json.dumps(a) for a in given).most_common(1)[0][0]
    for field in ("latency_s", "prompt_tokens", "completion_tokens"):
        values = [call[field] for call in calls if field in call]
        out[f"{field}_median"] = float(np.median(values)) if values else 0.0
    out["answers"] = {item.id: {c: answers[c][k] for c in CONDITIONS} for k, item in enumerate(items)}
    return out


def best_model(answerers: dict) -> dict | None:
    """The language-model setting (not the rule table) of highest accuracy among those valid often enough,
    held against ``TARGETS``: how far it falls short, and the kinds of item where it beats the rule table."""
    models = {n: a for n, a in answerers.items()
              if a["provider"] != "rules" and a["valid_rate"] >= TARGETS["valid_rate"]}
    if not models:
        return None
    name = max(models, key=lambda n: models[n]["accuracy"])
    a, rules = models[name], next((r for r in answerers.values() if r["provider"] == "rules"), None)
    gap = round(a["accuracy"] - a["shuffled_accuracy"], 6)
    kinds = a["accuracy_per_kind"]
    return {"answerer": name, "accuracy": a["accuracy"], "shuffled_gap": gap,
            "short_of_accuracy": round(max(0.0, TARGETS["accuracy"] - a["accuracy"]), 6),
            "short_of_gap": round(max(0.0, TARGETS["shuffled_gap"] - gap), 6),
            "meets": a["accuracy"] >= TARGETS["accuracy"] and gap >= TARGETS["shuffled_gap"]
            and a["changes_with_instruction"] > 0,
            "beats_rules_on": [k for k in kinds if rules and kinds[k] > rules["accuracy_per_kind"][k]],
            "behind_rules_on": [k for k in kinds if rules and kinds[k] < rules["accuracy_per_kind"][k]]}


def run(cfg: DictConfig, out_dir: Path) -> tuple[dict[str, float | int | str], list[Row]]:
    b = cfg.bench
    items = read_labelled(Path(b.set))
    contexts = condition_contexts(items, int(cfg.seed), str(b.content_free))
    spec = AdaptationSpec.from_config(cfg)
    results = {"set": Path(b.set).name, "items": len(items), "seed": int(cfg.seed),
               "always_default": score(items, [dict.fromkeys(GROUPS, "default")] * len(items)), "answerers": {}}
    llms = {name: answerer_spec(cfg, name, a) for name, a in b.answerers.items()}  # every config checked first
    for name, llm in llms.items():
        regulator = LanguageRegulator(llm, spec.editable, spec.choices, float(cfg.sim.control_dt),
                                      float(cfg.controller.terminal_scale), out_dir)
        try:
            results["answerers"][name] = evaluate(regulator, name, items, contexts)
        finally:
            regulator.close()
    results |= {"targets": TARGETS, "best": best_model(results["answerers"])}
    write_text(out_dir / "llm_eval.json", json.dumps(results, indent=1, sort_keys=True) + "\n")
    metrics: dict[str, float | int | str] = {"items": len(items),
                                             "always_default.accuracy": results["always_default"]["accuracy"]}
    rows: list[Row] = [("always default: accuracy", results["always_default"]["accuracy"], "")]
    if results["best"] is not None:
        metrics |= {f"best.{k}": results["best"][k] for k in ("answerer", "accuracy", "shuffled_gap", "meets")}
    for name, r in results["answerers"].items():
        for field in ("valid_rate", "accuracy", "shuffled_accuracy", "content_free_accuracy",
                      "changes_with_instruction", "latency_s_median", "prompt_tokens_median"):
            metrics[f"{name}.{field}"] = r[field]
            rows.append((f"{name}: {field}", r[field], "s" if field.startswith("latency") else ""))
    return metrics, rows
