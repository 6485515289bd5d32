"""From LLM text to a guarded update of λ (eqs. 16–19).

``extract_edits`` reads one JSON object of edits out of arbitrary text (plain, inside a markdown
fence, or with prose around it) and keeps only numeric entries of the editable set S (eq. 16b);
``guarded_update`` clips to the bounds (eq. 17), projects onto the per-parameter rate cap around
λ_{t−1} (eq. 18, cap = rate_fraction × range — see ``conf/adapt``), smooths with α_sm of λ_{t−1}
(eq. 19), clips to the bounds once more (so the output is inside them even from a λ_{t−1} that is
not, and whatever the rounding of eq. 19) and checks feasibility (v_min < v_ref ≤ v_max, W, R ≻ 0)
before applying; any failure keeps λ_{t−1}. Every dropped key or value is reported with its reason.
``EditableSet.check`` refuses a λ_0 outside the bounds at start.
"""

import json
import math
import re
from dataclasses import asdict, dataclass, fields

import numpy as np
from omegaconf import DictConfig

from pipeline.errors import ConfigError
from pipeline.params import NmpcParams

FENCE = re.compile(r"```(?:json)?\s*(.*?)```", re.S | re.I)


@dataclass(frozen=True)
class EditableSet:
    names: tuple[str, ...]
    lb: np.ndarray
    ub: np.ndarray
    rate_fraction: float
    units: tuple[str, ...]
    meanings: tuple[str, ...]

    @classmethod
    def from_config(cls, adapt: DictConfig) -> "EditableSet":
        known = {f.name for f in fields(NmpcParams)}
        names = tuple(adapt.editable)
        unknown = set(names) - known
        if unknown:
            raise ConfigError(f"adapt.editable: {sorted(unknown)} are not NMPC parameters")
        lb = np.array([float(adapt.editable[n].lb) for n in names])
        ub = np.array([float(adapt.editable[n].ub) for n in names])
        bad = [n for n, lo, hi in zip(names, lb, ub, strict=True) if not lo < hi]
        if bad:
            raise ConfigError(f"adapt.editable: lb ≥ ub for {bad}")
        return cls(names, lb, ub, float(adapt.gate.rate_fraction), tuple(str(adapt.editable[n].unit) for n in names),
                   tuple(str(adapt.editable[n].meaning) for n in names))

    def vector(self, params: NmpcParams) -> np.ndarray:
        return np.array([getattr(params, n) for n in self.names])

    def check(self, params: NmpcParams) -> None:
        """λ_0 inside Table III's bounds, or a ConfigError naming the first parameter outside them."""
        for name, value, lo, hi in zip(self.names, self.vector(params), self.lb, self.ub, strict=True):
            if not lo <= value <= hi:
                raise ConfigError(f"controller.params.{name}={value:g} lies outside its bounds [{lo:g}, {hi:g}] "
                                  "(adapt.editable): the regulator could never bring it back")

    def values(self, params: NmpcParams) -> dict[str, float]:
        return {n: float(getattr(params, n)) for n in self.names}

    def json_schema(self) -> dict:
        """The answer's shape as a JSON Schema (eq. 16b made a grammar by a server that supports it): keys
        ⊂ S, numbers within Table III's bounds, nothing else. The gate still checks every answer."""
        return {"type": "object", "additionalProperties": False,
                "properties": {n: {"type": "number", "minimum": float(lo), "maximum": float(hi)}
                               for n, lo, hi in zip(self.names, self.lb, self.ub, strict=True)}}


def _json_objects(text: str) -> list[str]:
    """Candidate JSON objects: fenced blocks first, then every balanced {...} span in the text."""
    candidates = [m.group(1) for m in FENCE.finditer(text)]
    depth, start = 0, None
    for i, ch in enumerate(text):
        if ch == "{":
            start = i if depth == 0 else start
            depth += 1
        elif ch == "}" and depth:
            depth -= 1
            if depth == 0:
                candidates.append(text[start: i + 1])
    return [text.strip(), *candidates]


def first_object(text: str) -> dict | None:
    """The first JSON object in the text (plain, fenced or amid prose), or None."""
    for candidate in _json_objects(text if isinstance(text, str) else ""):
        try:
            parsed = json.loads(candidate)
        except (ValueError, RecursionError):  # malformed, too many digits, or nested past the parser's depth
            continue
        if isinstance(parsed, dict):
            return parsed
    return None


def has_json_object(text: str) -> bool:
    """Parseable in the sense of eq. 16b: the text holds a JSON object (only such answers are cached)."""
    return first_object(text) is not None


def extract_edits(text: str, editable: EditableSet) -> tuple[dict[str, float], list[tuple[str, str]]]:
    """(edits restricted to S, [(key, why dropped)]); no parsable object → no edits."""
    obj = first_object(text)
    if obj is None:
        return {}, [("*", "no JSON object in the response")]
    edits, dropped = {}, []
    for key, value in obj.items():
        if key not in editable.names:
            dropped.append((str(key), "not in the editable set"))
            continue
        if isinstance(value, bool) or not isinstance(value, int | float | str):
            dropped.append((key, f"not a number: {value!r}"[:120]))
            continue
        try:
            number = float(value)
        except (ValueError, OverflowError):  # text, or an integer of hundreds of digits
            dropped.append((key, f"not a number: {str(value)[:80]!r}"))
            continue
        if not math.isfinite(number):
            dropped.append((key, f"not finite: {value!r}"))
            continue
        edits[key] = number
    return edits, dropped


def feasible(params: NmpcParams) -> str | None:
    """None when λ may be applied, else the reason."""
    if not params.v_min < params.v_ref <= params.v_max:
        return f"v_min < v_ref ≤ v_max fails ({params.v_min:g}, {params.v_ref:g}, {params.v_max:g})"
    if np.any(params.W <= 0) or np.any(params.R <= 0):
        return "W, R must be positive definite"
    return None


def guarded_update(prev: NmpcParams, edits: dict[str, float], editable: EditableSet) -> tuple[NmpcParams, dict]:
    """λ_t from λ_{t−1} and the extracted edits (eqs. 17–19); infeasible → λ_{t−1}."""
    lam_prev = editable.vector(prev)
    proposed = np.array([edits.get(n, v) for n, v in zip(editable.names, lam_prev, strict=True)])
    clipped = np.clip(proposed, editable.lb, editable.ub)                       # eq. 17
    cap = editable.rate_fraction * (editable.ub - editable.lb)
    projected = np.clip(clipped, lam_prev - cap, lam_prev + cap)                # eq. 18 (ℓ∞ ball, per parameter)
    lam = np.clip((1 - prev.alpha_sm) * lam_prev + prev.alpha_sm * projected,  # eq. 19, then inside the bounds
                  editable.lb, editable.ub)
    candidate = NmpcParams(**{**asdict(prev), **dict(zip(editable.names, lam.tolist(), strict=True))})
    reason = feasible(candidate)
    report = {"clipped": [n for n, a, b in zip(editable.names, proposed, clipped, strict=True) if a != b],
              "rate_limited": [n for n, a, b in zip(editable.names, clipped, projected, strict=True) if a != b],
              "rejected": reason}
    return (prev, report) if reason else (candidate, report)
