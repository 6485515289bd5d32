"""A frozen spec from a config mapping, each field converted by its annotation: what every ``from_config``
below ``stages/`` shares, so that a missing, unknown or mistyped key is one line naming it (``sim.lidar.range``).

Fields are ``int``, ``float``, ``str``, ``bool``, ``tuple[X, ...]``, a fixed ``tuple[X, Y]``,
``dict[str, X]``, ``X | None`` or another spec (a nested mapping). An ``int`` is accepted where a
``float`` is declared (YAML writes ``100`` for 100.0); a ``bool`` is never a number.
"""

import dataclasses
import types
import typing
from collections.abc import Mapping, Sequence
from typing import Any, TypeVar

from pipeline.errors import ConfigError

S = TypeVar("S")


def build_spec(cls: type[S], values: Any, where: str, ignore: tuple[str, ...] = ()) -> S:
    """``cls`` from ``values``: a mapping with exactly its fields (those with defaults optional), besides the
    keys in ``ignore`` (another spec's: ``model.store`` belongs to the model store, not the network)."""
    if not isinstance(values, Mapping):
        raise ConfigError(f"{where}: expected a mapping of {cls.__name__}'s keys, got {values!r}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    if unknown := sorted(set(values) - set(fields) - set(ignore)):
        raise ConfigError(f"{where}: unknown key(s) {', '.join(map(str, unknown))}; expected {', '.join(fields)}")
    required = [n for n, f in fields.items()
                if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING]
    if missing := [n for n in required if n not in values]:
        raise ConfigError(f"{where}: missing key(s) {', '.join(missing)}")
    hints = typing.get_type_hints(cls)
    return cls(**{name: _convert(hints[name], values[name], f"{where}.{name}") for name in fields if name in values})


def _convert(kind: Any, value: Any, where: str) -> Any:
    origin, args = typing.get_origin(kind), typing.get_args(kind)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        (inner,) = [a for a in args if a is not type(None)]
        return _convert(inner, value, where)
    if dataclasses.is_dataclass(kind):
        return build_spec(kind, value, where)
    if origin is tuple:
        if isinstance(value, str | bytes) or not isinstance(value, Sequence):
            raise ConfigError(f"{where}={value!r}: expected a list")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(args[0], v, f"{where}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            raise ConfigError(f"{where}={list(value)}: expected {len(args)} values")
        return tuple(_convert(a, v, f"{where}[{i}]") for i, (a, v) in enumerate(zip(args, value, strict=True)))
    if origin is dict:
        if not isinstance(value, Mapping):
            raise ConfigError(f"{where}={value!r}: expected a mapping")
        return {str(k): _convert(args[1], v, f"{where}.{k}") for k, v in value.items()}
    if kind is float and isinstance(value, int | float) and not isinstance(value, bool):
        return float(value)
    if kind in (int, str, bool) and type(value) is kind:
        return value
    raise ConfigError(f"{where}={value!r}: expected {getattr(kind, '__name__', kind)}")
