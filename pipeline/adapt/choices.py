"""The ``choices`` task (``llm.task=choices``): λ̃_t of eq. 15b as one choice per parameter group.

A small model cannot write Table III's numbers, but it can pick one of three words per group:
``speed`` (v_ref, v_max), ``level`` (W_pitch), ``flippers`` (W_front, W_rear, Kp_front, Kp_rear) and
``smoothness`` (du_max, alpha_sm), each ``lower | default | raise``. The answer is one JSON object with
every group as a required key and an enum value (``json_schema``, a grammar on a llama.cpp server), so a
well-formed answer is valid by construction. Code, not the model, turns it into λ: ``default`` is λ_0,
``lower``/``raise`` the values ``adapt.choices`` documents per parameter, inside Table III's bounds. Those
λ then pass the same guarded update as any edit (eqs. 17–19).
"""

import hashlib
import json
from dataclasses import dataclass

from omegaconf import DictConfig

from pipeline.adapt.gate import EditableSet, first_object
from pipeline.errors import ConfigError
from pipeline.params import NmpcParams

GROUPS = ("speed", "level", "flippers", "smoothness")
OPTIONS = ("lower", "default", "raise")


@dataclass(frozen=True)
class ChoiceSet:
    """``groups``: each group's parameters; ``values``: per parameter, λ under (lower, default, raise),
    default being λ_0. For ``smoothness`` "raise" means smoother (a lower du_max), as the config says."""

    groups: dict[str, tuple[str, ...]]
    values: dict[str, tuple[float, float, float]]

    @classmethod
    def from_config(cls, choices: DictConfig, editable: EditableSet, base: NmpcParams) -> "ChoiceSet":
        """``choices``: ``adapt.choices`` ({group: {parameter: [λ under lower, λ under raise]}}); ``base``: λ_0."""
        if set(choices) != set(GROUPS):
            raise ConfigError(f"adapt.choices: the groups are {', '.join(GROUPS)} (got {', '.join(choices)})")
        bounds = dict(zip(editable.names, zip(editable.lb, editable.ub, strict=True), strict=True))
        groups, values = {}, {}
        for group in GROUPS:
            groups[group] = tuple(choices[group])
            for name in groups[group]:
                where = f"adapt.choices.{group}.{name}"
                if name not in bounds:
                    raise ConfigError(f"{where}: not in the editable set (adapt.editable)")
                if name in values:
                    raise ConfigError(f"{where}: already in another group")
                pair = list(choices[group][name])
                if len(pair) != 2:
                    raise ConfigError(f"{where}: [λ under lower, λ under raise], got {pair}")
                lower, upper = (float(v) for v in pair)
                default = float(getattr(base, name))
                lo, hi = bounds[name]
                if not all(lo <= v <= hi for v in (lower, default, upper)):
                    raise ConfigError(f"{where}: {lower:g}, λ_0 {default:g} and {upper:g} must lie in [{lo:g}, {hi:g}]")
                if not (lower <= default <= upper or lower >= default >= upper):
                    raise ConfigError(f"{where}: λ_0 {default:g} must lie between {lower:g} and {upper:g}")
                values[name] = (lower, default, upper)
        return cls(groups, values)

    def json_schema(self) -> dict:
        """Every group required, each an enum of ``OPTIONS``, nothing else, in ``GROUPS`` order."""
        return {"type": "object", "additionalProperties": False, "required": list(GROUPS),
                "properties": {g: {"type": "string", "enum": list(OPTIONS)} for g in GROUPS}}

    def digest(self) -> str:
        """A hash of the mapping: an answerer that reads it (the rule table) keys its answers on it."""
        return hashlib.sha256(json.dumps([self.groups, self.values], sort_keys=True).encode()).hexdigest()[:10]

    def edits(self, answer: dict[str, str]) -> dict[str, float]:
        """λ for every parameter of every group under ``answer`` (a ``parse``d one)."""
        return {name: self.values[name][OPTIONS.index(answer[group])]
                for group, names in self.groups.items() for name in names}

    def of_edits(self, edits: dict[str, float]) -> dict[str, str]:
        """The answer nearest to numeric edits (the rule table's): per group, the option nearest to the
        edited parameter that moves furthest from λ_0 relative to its lower–raise span; unedited: default."""
        answer = {}
        for group, names in self.groups.items():
            best, choice = 0.0, "default"
            for name in names:
                if name not in edits:
                    continue
                lower, default, upper = self.values[name]
                span = abs(upper - lower) or 1.0
                if abs(edits[name] - default) / span > best:
                    best = abs(edits[name] - default) / span
                    choice = min(OPTIONS, key=lambda o: abs(self.values[name][OPTIONS.index(o)] - edits[name]))
            answer[group] = choice
        return answer


def parse(text: str) -> tuple[dict[str, str] | None, str | None]:
    """(the answer, None) when the text holds one JSON object with exactly the groups, each an option;
    else (None, what is wrong)."""
    obj = first_object(text)
    if obj is None:
        return None, "no JSON object in the response"
    if set(obj) != set(GROUPS):
        return None, f"keys {sorted(obj)}, not {sorted(GROUPS)}"
    bad = [g for g in GROUPS if obj[g] not in OPTIONS]
    if bad:
        return None, f"{bad[0]}={obj[bad[0]]!r} is not one of {', '.join(OPTIONS)}"
    return {g: obj[g] for g in GROUPS}, None
