"""bench=llm: the local language model (``llm=smollm2``) on real prompts, beside a cache hit.

The prompts are real: the contexts of ``contexts`` committed rule-table records (states, history and
terrain from episodes; as many of each terrain class as there are), rendered in each template
(``full``, ``compact``), each with and without the editable set's JSON Schema. Every call streams, so
the time to the first token is the prefill (prompt tokens / that time) and the rest the decode
(generated tokens / the remaining time). One server serves every call, as in an episode, so its prefix
cache (the shared system message) is part of what is measured. *keys in S*: one JSON object of numbers,
every key in S, at least one; *valid*: that, and every value within its bounds; *changes λ*: at least
one value differs from λ_{t−1}.
A cache hit is ``LlmCache.complete`` on a stored answer (median of ``hit_repeats``); the ratio is the
recorded configuration's median call latency over it.
"""

import json
import time
from pathlib import Path

import numpy as np
from omegaconf import DictConfig, OmegaConf

from pipeline.adapt.cache import LlmCache, record_paths
from pipeline.adapt.completion import Completion, LlmRequest
from pipeline.adapt.gate import EditableSet, extract_edits, has_json_object
from pipeline.adapt.prompt import TEMPLATES, compact_messages, context_of, full_messages
from pipeline.adapt.server import ManagedClient
from pipeline.adapt.specs import LlmSpec
from pipeline.errors import ConfigError
from pipeline.results import write_text

Row = tuple[str, float | int | str, str]


def real_contexts(records: Path, count: int) -> list[tuple[str, dict]]:
    """(system message, context) of ``count`` committed full-template records, round robin over terrain class."""
    by_class: dict[str, list] = {}
    for path in record_paths(records):
        entry = json.loads(path.read_text())
        if entry["request"]["template_version"] == TEMPLATES["full"]:
            messages = entry["request"]["messages"]
            context = context_of(messages)
            by_class.setdefault(context["terrain"]["class"], []).append((messages[0]["content"], context))
    picked, classes = [], sorted(by_class)
    while len(picked) < count and any(by_class.values()):
        for c in classes:
            if by_class[c] and len(picked) < count:
                picked.append(by_class[c].pop(0))
    if not picked:
        raise ConfigError(f"bench=llm: no committed {TEMPLATES['full']} records in {records} to take prompts from")
    return picked


def judge(text: str, context: dict, editable: EditableSet) -> tuple[bool, bool, bool]:
    """(keys in S: one JSON object of numbers, every key in S, at least one; valid: that and every value
    inside its bounds; changes λ) of one answer."""
    edits, dropped = extract_edits(text, editable)
    bounds = {n: (lo, hi) for n, lo, hi in zip(editable.names, editable.lb, editable.ub, strict=True)}
    in_set = bool(edits) and not dropped
    valid = in_set and all(bounds[k][0] <= v <= bounds[k][1] for k, v in edits.items())
    return in_set, valid, any(v != context["active_parameters"][k] for k, v in edits.items())


def streamed(client, model: str, messages: list[dict], sampling: dict, timeout_s: float) -> dict:
    """One streamed call: latency, time to first token, prompt and generated tokens, text."""
    t0 = time.perf_counter()
    first, parts, usage = None, [], None
    stream = client.chat.completions.create(model=model, messages=messages, stream=True, timeout=timeout_s,
                                            **sampling)
    for chunk in stream:
        if chunk.choices and chunk.choices[0].delta.content:
            first = first or time.perf_counter()
            parts.append(chunk.choices[0].delta.content)
        if getattr(chunk, "usage", None):
            usage = chunk.usage
    end = time.perf_counter()
    first = first or end
    if usage is None:  # llama-cpp-python's stream carries no usage: the prompt again, one token (its KV is cached)
        usage = client.chat.completions.create(model=model, messages=messages, max_tokens=1, temperature=0.0,
                                               timeout=timeout_s).usage
        usage.completion_tokens = len(parts)  # a streamed chunk is one token
    return {"latency_s": end - t0, "ttft_s": first - t0, "prompt_tokens": usage.prompt_tokens,
            "completion_tokens": usage.completion_tokens, "text": "".join(parts)}


def cache_hit_ms(out_dir: Path, repeats: int) -> float:
    """The median time of ``LlmCache.complete`` serving a stored answer (ms)."""
    request = LlmRequest("openai", "bench", TEMPLATES["compact"], [{"role": "user", "content": "x" * 2000}], {})
    with LlmCache(out_dir / "cache", "record") as cache:
        cache.complete(request, lambda: Completion('{"v_ref": 0.2}', "bench", "stop", {}, 0.0, "bench"),
                       has_json_object)
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            cache.complete(request, lambda: None, has_json_object)
            times.append(time.perf_counter() - t0)
    return float(np.median(times) * 1e3)


def run(cfg: DictConfig, out_dir: Path) -> tuple[dict[str, float | int], list[Row]]:
    import openai

    b, editable = cfg.bench, EditableSet.from_config(cfg.adapt)
    if not cfg.llm.get("server"):
        raise ConfigError("bench=llm times a managed local model: use llm=smollm2 (or another llm with a server)")
    contexts = real_contexts(Path(b.records), int(b.contexts))
    sampling = OmegaConf.to_container(cfg.llm.sampling, resolve=True)
    managed = ManagedClient(LlmSpec.from_config(cfg.llm), out_dir)
    metrics: dict[str, float | int] = {"contexts": len(contexts), **{f"runtime.{k}": v for k, v in
                                                                      managed.runtime.items()}}
    rows: list[Row] = []
    calls = []
    try:
        client = openai.OpenAI(api_key="not-needed", base_url=managed.server.url, max_retries=0)
        for template in TEMPLATES:
            for schema in (False, True):
                extra = {"response_format": {"type": "json_object", "schema": editable.json_schema()}} if schema \
                    else {}
                for system, context in contexts:
                    messages = full_messages(system, context) if template == "full" else compact_messages(context)
                    call = streamed(client, str(cfg.llm.model), messages, {**sampling, **extra},
                                    float(cfg.llm.timeout_s))
                    call["in_set"], call["valid"], call["changes"] = judge(call["text"], context, editable)
                    calls.append({"template": template, "schema": schema, **call})
    finally:
        managed.close()
    write_text(out_dir / "calls.jsonl", "".join(json.dumps(c) + "\n" for c in calls))
    for template in TEMPLATES:
        for schema in (False, True):
            sel = [c for c in calls if c["template"] == template and c["schema"] == schema]
            name = f"{template}.{'schema' if schema else 'free'}"
            prefill = [c["prompt_tokens"] / c["ttft_s"] for c in sel if c["prompt_tokens"] and c["ttft_s"] > 0]
            decode = [(c["completion_tokens"] - 1) / (c["latency_s"] - c["ttft_s"]) for c in sel
                      if c["completion_tokens"] > 1 and c["latency_s"] > c["ttft_s"]]
            got = {"in_set_rate": float(np.mean([c["in_set"] for c in sel])),
                   "valid_rate": float(np.mean([c["valid"] for c in sel])),
                   "changes_rate": float(np.mean([c["changes"] for c in sel])),
                   "prompt_tokens_median": float(np.median([c["prompt_tokens"] or 0 for c in sel])),
                   "completion_tokens_median": float(np.median([c["completion_tokens"] for c in sel])),
                   "latency_s_median": float(np.median([c["latency_s"] for c in sel])),
                   "prefill_tok_s_median": float(np.median(prefill)) if prefill else float("nan"),
                   "decode_tok_s_median": float(np.median(decode)) if decode else float("nan")}
            metrics |= {f"{name}.{k}": v for k, v in got.items()}
            rows += [(f"{name} keys in S / valid / changes λ",
                      f"{got['in_set_rate']:.2f} / {got['valid_rate']:.2f} / {got['changes_rate']:.2f}",
                      f"of {len(sel)}"),
                     (f"{name} prompt tokens", got["prompt_tokens_median"], "median"),
                     (f"{name} latency per call", got["latency_s_median"], "s, median"),
                     (f"{name} prefill", got["prefill_tok_s_median"], "tokens/s, median"),
                     (f"{name} decode", got["decode_tok_s_median"], "tokens/s, median")]
    hit = cache_hit_ms(out_dir, int(b.hit_repeats))
    recorded = f"{cfg.llm.get('template', 'full')}.{'schema' if cfg.llm.get('schema') else 'free'}"
    metrics |= {"cache_hit_ms": hit, "recorded_configuration": recorded,
                "call_over_hit": metrics[f"{recorded}.latency_s_median"] * 1e3 / hit}
    rows += [("cache hit", hit, "ms, median"),
             (f"call ({recorded}) / cache hit", metrics["call_over_hit"], "×")]
    return metrics, rows
