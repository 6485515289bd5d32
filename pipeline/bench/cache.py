"""bench=cache: LLM cache latency on realistic prompts (target ``wall_hit_ms_median`` ≤ 1 ms).

``entries`` prompts built by the prompt builder from varied states are recorded through the
rule-based client into a fresh cache under the output folder; then every prompt is served from it
``hit_repeats`` times. Also timed: the key alone, the regulator's whole update on a hit (prompt →
key → lookup → extraction → guarded update) and importing the committed text form into a new cache.
"""

import time
from pathlib import Path

import numpy as np
from omegaconf import DictConfig, OmegaConf

from pipeline.adapt.cache import LlmCache, request_key
from pipeline.adapt.clients import complete
from pipeline.adapt.completion import LlmRequest
from pipeline.adapt.gate import has_json_object
from pipeline.adapt.prompt import TEMPLATE_VERSION, build_messages, terrain_summary
from pipeline.adapt.regulator import LanguageRegulator, make_client
from pipeline.adapt.specs import AdaptationSpec, LlmSpec
from pipeline.errors import ConfigError
from pipeline.params import NmpcParams

Row = tuple[str, float | int | str, str]


def _ms(samples: list[float]) -> tuple[float, float]:
    return float(np.median(samples) * 1e3), float(np.percentile(samples, 99) * 1e3)


def run(cfg: DictConfig, out_dir: Path) -> tuple[dict[str, float | int], list[Row]]:
    b, rng = cfg.bench, np.random.default_rng(int(cfg.seed))
    if cfg.llm.provider != "rules":
        raise ConfigError(f"bench=cache records through llm=rules (never a network LLM), not llm={cfg.llm.provider}")
    llm = LlmSpec.from_config(OmegaConf.merge(cfg.llm, {"cache": {"mode": "record", "dir": str(out_dir / "cache")}}))
    spec = AdaptationSpec.from_config(cfg)
    regulator = LanguageRegulator(llm, spec.editable, spec.choices, float(cfg.sim.control_dt),
                                  float(cfg.controller.terminal_scale))
    client, params = make_client(llm), NmpcParams.from_config(cfg.controller.params)
    n_m, d_m = int(cfg.sim.sensing.n_m), float(cfg.sim.sensing.d_m)
    contexts = []
    for _ in range(int(b.entries)):
        step = rng.uniform(-0.25, 0.25)
        heights = np.where(np.arange(2 * n_m + 1) > n_m + rng.integers(2, 12), step, 0.0)
        terrain = terrain_summary(heights, d_m, spec.track_length, spec.reach, spec.prompt)
        state, u = rng.normal(size=5) * 0.1, rng.normal(size=3) * 0.1
        history = rng.normal(size=(int(cfg.sim.sensing.history), 8)) * 0.1
        contexts.append((state, u, history, terrain))
    instruction = "Descend the stairs gently, avoid impacts."
    requests = [LlmRequest("rules", client.model, TEMPLATE_VERSION,
                           build_messages(regulator.system, instruction, *c, params, regulator.editable), {})
                for c in contexts]
    cache = regulator.cache
    miss, key_t, hit, update_t = [], [], [], []
    for req in requests:
        t0 = time.perf_counter()
        cache.complete(req, lambda req=req: complete(client, req, llm), has_json_object)
        miss.append(time.perf_counter() - t0)
    for _ in range(int(b.hit_repeats)):
        for req in requests:
            t0 = time.perf_counter()
            request_key(req)
            t1 = time.perf_counter()
            _, _, cached = cache.complete(req, lambda: None, has_json_object)
            t2 = time.perf_counter()
            if not cached:
                raise RuntimeError(f"bench=cache: a recorded prompt missed the cache ({request_key(req)})")
            key_t.append(t1 - t0)
            hit.append(t2 - t1)
    for c in contexts:
        t0 = time.perf_counter()
        regulator.update(instruction, 0.0, 0, c[0], c[1], c[2], c[3], params)
        update_t.append(time.perf_counter() - t0)
    cache.export()
    regulator.close()
    t0 = time.perf_counter()
    (out_dir / "imported" / "llm").parent.mkdir()
    (out_dir / "imported" / "llm").symlink_to(out_dir / "cache" / "llm")
    with LlmCache(out_dir / "imported", "replay") as fresh:
        imported = len(fresh.stored_keys())
    import_s = time.perf_counter() - t0

    (miss_med, miss_p99), (hit_med, hit_p99) = _ms(miss), _ms(hit)
    (key_med, _), (upd_med, upd_p99) = _ms(key_t), _ms(update_t)
    prompt_chars = int(np.mean([sum(len(m["content"]) for m in r.messages) for r in requests]))
    metrics = {"entries": len(requests), "prompt_chars_mean": prompt_chars,
               "wall_hit_ms_median": hit_med, "wall_hit_ms_p99": hit_p99, "wall_key_ms_median": key_med,
               "wall_record_ms_median": miss_med, "wall_record_ms_p99": miss_p99,
               "wall_update_on_hit_ms_median": upd_med, "wall_update_on_hit_ms_p99": upd_p99,
               "wall_import_s": import_s, "imported": imported,
               "wall_target_hit_ms": float(b.target_hit_ms), "wall_meets_target": hit_med <= float(b.target_hit_ms)}
    rows: list[Row] = [("entries (prompt chars, mean)", f"{len(requests)} ({prompt_chars})", ""),
                       ("hit, median", hit_med, f"ms (target ≤ {b.target_hit_ms:g})"), ("hit, p99", hit_p99, "ms"),
                       ("key (canonical JSON + SHA-256)", key_med, "ms"),
                       ("record a miss (rules client, lock, store)", miss_med, "ms"),
                       ("regulator update on a hit, median / p99", f"{upd_med:.3g} / {upd_p99:.3g}", "ms"),
                       (f"import {imported} committed records", import_s, "s")]
    return metrics, rows
