"""Labelled instructions for the ``choices`` task: the evaluation set (``bench=llm_eval``) and the worked
examples of a few-shot prompt (``llm.exemplars``) share one JSONL format, one object a line:

``{"id": str, "instruction": str, "terrain_class": "flat"|"ascend"|"descend", "context": {...}?,
"expect": {"speed": "lower"|"default"|"raise"|null, "level": …, "flippers": …, "smoothness": …}}``

``null`` accepts any answer for that group. ``context`` is what the prompt shows besides the instruction
(``prompt.choices_context`` less the instruction: the terrain summary, pitch, speed command, λ_{t−1}),
taken from a recorded episode; without one, the item takes its class's default context.
"""

import json
from dataclasses import dataclass
from pathlib import Path

from pipeline.adapt.choices import GROUPS, OPTIONS
from pipeline.adapt.specs import CLASSES
from pipeline.errors import InputError

CONTEXT_KEYS = ("terrain", "pitch_rad", "speed_cmd", "active_parameters")


@dataclass(frozen=True)
class LabelledItem:
    id: str
    instruction: str
    terrain_class: str
    context: dict  # with the instruction: ``prompt.choices_context``'s shape
    expect: dict[str, str | None]


def _context(raw: object, terrain_class: str, where: str) -> dict:
    if not isinstance(raw, dict) or set(raw) != set(CONTEXT_KEYS):
        raise InputError(f"{where}: context must hold exactly {', '.join(CONTEXT_KEYS)}")
    if not isinstance(raw["terrain"], dict) or raw["terrain"].get("class") != terrain_class:
        raise InputError(f"{where}: context.terrain.class must be the item's terrain_class {terrain_class!r}")
    active = raw["active_parameters"]
    numbers = [raw["pitch_rad"], raw["speed_cmd"], *(active.values() if isinstance(active, dict) else [None])]
    if not all(isinstance(v, int | float) and not isinstance(v, bool) for v in numbers):
        raise InputError(f"{where}: context.pitch_rad, speed_cmd and active_parameters must be numbers")
    return raw


def read_labelled(path: Path, contexts: dict[str, dict] | None = None, complete: bool = False) -> list[LabelledItem]:
    """The items of ``path``; ``contexts``: the default context per class; ``complete``: every group labelled
    (worked examples). A malformed line is an ``InputError`` naming the file, the line and the field."""
    path = Path(path)
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: cannot read the labelled set ({exc})") from exc
    items, seen = [], set()
    for number, line in enumerate(lines, 1):
        if not line.strip():
            continue
        where = f"{path}:{number}"
        try:
            raw = json.loads(line)
        except json.JSONDecodeError as exc:
            raise InputError(f"{where}: not JSON ({exc.msg} at column {exc.colno})") from None
        if not isinstance(raw, dict):
            raise InputError(f"{where}: one JSON object a line")
        if unknown := set(raw) - {"id", "instruction", "terrain_class", "context", "expect"}:
            raise InputError(f"{where}: unknown keys {sorted(unknown)}")
        for key in ("id", "instruction", "terrain_class"):
            if not isinstance(raw.get(key), str):
                raise InputError(f"{where}: {key} must be a string")
        if raw["id"] in seen:
            raise InputError(f"{where}: id {raw['id']!r} occurs twice")
        seen.add(raw["id"])
        terrain_class = raw["terrain_class"]
        if terrain_class not in CLASSES:
            raise InputError(f"{where}: terrain_class {terrain_class!r} is not one of {', '.join(CLASSES)}")
        expect = raw.get("expect")
        if not isinstance(expect, dict) or set(expect) != set(GROUPS):
            raise InputError(f"{where}: expect must hold exactly {', '.join(GROUPS)}")
        for group, label in expect.items():
            if label not in (*OPTIONS, *(() if complete else (None,))):
                raise InputError(f"{where}: expect.{group}={label!r} is not one of {', '.join(OPTIONS)}"
                                 + ("" if complete else " or null"))
        if "context" in raw:
            context = _context(raw["context"], terrain_class, where)
        elif contexts is not None and terrain_class in contexts:
            context = contexts[terrain_class]
        else:
            raise InputError(f"{where}: no context, and no default context for class {terrain_class!r}")
        items.append(LabelledItem(raw["id"], raw["instruction"], terrain_class,
                                  {**context, "instruction": raw["instruction"]}, dict(expect)))
    if not items:
        raise InputError(f"{path}: no labelled items")
    return items
