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


def candidates() -> list[tuple[str, str, str]]:
    """What ``llm.decode=score`` scores: per group and option, (group, option, the answer's text up to that
    option), the groups before it at ``default``, spelled as ``json.dumps`` spells an answer. Each option is
    then one token after the prefix, so its log-probability there is the candidate's log-likelihood."""
    out = []
    for i, group in enumerate(GROUPS):
        prefix = "{" + "".join(f'"{g}": "default", ' for g in GROUPS[:i]) + f'"{group}": "'
        out += [(group, option, prefix) for option in OPTIONS]
    return out


def parse_scores(text: str) -> dict[str, dict[str, float]] | None:
    """A scoring answer's log-likelihoods ({group: {option: log p}}), or None when it is not one."""
    obj = first_object(text)
    ok = (obj is not None and set(obj) == set(GROUPS)
          and all(isinstance(obj[g], dict) and set(obj[g]) == set(OPTIONS) for g in GROUPS)
          and all(isinstance(v, int | float) and not isinstance(v, bool) for g in GROUPS for v in obj[g].values()))
    return {g: {o: float(obj[g][o]) for o in OPTIONS} for g in GROUPS} if ok else None


def decide(scores: dict[str, dict[str, float]], content_free: dict[str, dict[str, float]] | None = None
           ) -> dict[str, str]:
    """Per group the option of highest log-likelihood, less its log-likelihood after the content-free input
    where one is given: argmax p(o | x) / p(o | N/A), the calibration of "Calibrate Before Use" (arXiv
    2102.09690), which makes the content-free input itself answer ``default``. Ties go to ``default``."""
    answer = {}
    for g in GROUPS:
        shift = content_free[g] if content_free is not None else dict.fromkeys(OPTIONS, 0.0)
        score = {o: scores[g][o] - shift[o] for o in OPTIONS}
        answer[g] = max(("default", "lower", "raise"), key=lambda o: score[o])  # max keeps the first of a tie
    return answer
