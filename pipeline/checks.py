"""The composed config checked before a job starts: every value a stage relies on has the right type
and range, or the job ends in one line naming the key (``ConfigError``, exit 2) — not in a library's
traceback somewhere inside the run."""

import math
from collections.abc import Callable

from omegaconf import DictConfig, OmegaConf

from pipeline.errors import SECRET, ConfigError

Rule = tuple[str, type, Callable[[float], bool], str]
POSITIVE, NON_NEGATIVE = (lambda v: v > 0, "> 0"), (lambda v: v >= 0, "≥ 0")
RULES: list[Rule] = [
    ("seed", int, *NON_NEGATIVE), ("repeat", int, *NON_NEGATIVE),
    ("sim.control_dt", float, *POSITIVE), ("sim.timeout_s", float, *POSITIVE), ("sim.sensing.d_m", float, *POSITIVE),
    ("sim.heightmap.resolution", float, *POSITIVE),
    ("terrain.riser", float, *POSITIVE), ("terrain.tread", float, *POSITIVE), ("terrain.steps", int, *POSITIVE),
    ("terrain.height", float, *POSITIVE), ("terrain.length", float, *POSITIVE),
    ("sim.physics_hz", float, *POSITIVE), ("sim.lidar.rays_per_fan", int, lambda v: v >= 1, "≥ 1"),
    ("terrain.goal_x", float, lambda v: True, "finite"),
    ("verify.limit", int, lambda v: v >= 1, "≥ 1 (null: every row)"), ("verify.row_timeout_s", float, *POSITIVE),
    ("llm.timeout_s", float, *POSITIVE), ("llm.deadline_s", float, *POSITIVE), ("llm.max_retries", int, *NON_NEGATIVE),
    ("data.samples", int, *POSITIVE), ("data.workers", int, lambda v: v >= 1, "≥ 1"),
]


def _number(key: str, value: object, kind: type) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or (kind is int and float(value) != int(value)):
        raise ConfigError(f"{key}={value!r}: expected {'an integer' if kind is int else 'a number'}")
    if not math.isfinite(value):
        raise ConfigError(f"{key}={value!r}: expected a finite number")
    return float(value)


def check(cfg: DictConfig) -> None:
    """Raise a ``ConfigError`` naming the first key with a bad value (or a secret in the config)."""
    for key, kind, ok, expected in RULES:
        value = OmegaConf.select(cfg, key, default=None)
        if value is not None and not ok(_number(key, value, kind)):
            raise ConfigError(f"{key}={value!r}: must be {expected}")
    d_m, resolution = OmegaConf.select(cfg, "sim.sensing.d_m"), OmegaConf.select(cfg, "sim.heightmap.resolution")
    if d_m is not None and resolution is not None and resolution > d_m + 1e-12:
        raise ConfigError(f"sim.heightmap.resolution={resolution}: must be ≤ sim.sensing.d_m={d_m} (a coarser map "
                          "cannot be sampled at d_m)")
    for key, value in _leaves(OmegaConf.to_container(cfg, resolve=True)):
        if isinstance(value, str) and SECRET.search(value):
            raise ConfigError(f"{key} holds something shaped like an API key or a URL's user:password (not echoed): "
                              "credentials are read only from the environment variable that llm.api_key_env names")


def _leaves(node: object, prefix: str = "") -> list[tuple[str, object]]:
    if isinstance(node, dict):
        return [leaf for k, v in node.items() for leaf in _leaves(v, f"{prefix}{k}.")]
    if isinstance(node, list):
        return [leaf for i, v in enumerate(node) for leaf in _leaves(v, f"{prefix}{i}.")]
    return [(prefix[:-1], node)]
