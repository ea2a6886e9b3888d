"""Validated frozen dataclasses: one place that checks a setting where it enters.

Every configuration class of the package (the run configuration's sections and each
posterior method's hyperparameters) declares its fields with :func:`setting`, which
records a help text and the allowed values (type from the annotation, bounds, choices
from a registry). :func:`check` validates an instance against them, so a negative
variance, a non-integer count, an unknown choice or a string where a number belongs is
refused with one line naming the field, wherever the value came from (Python, a CLI
flag, a sweep file, a config.json).
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from typing import Any, Callable, Iterable, Mapping

__all__ = ["ConfigError", "setting", "check", "build", "to_dict", "describe", "field_type"]


class ConfigError(ValueError):
    """An invalid setting; the message names the field and the value."""


_MISSING = dataclasses.MISSING


def setting(
    default: Any = _MISSING,
    *,
    help: str = "",
    ge: float | None = None,
    gt: float | None = None,
    le: float | None = None,
    lt: float | None = None,
    choices: Iterable[str] | Callable[[], Iterable[str]] | None = None,
    factory: Callable[[], Any] | None = None,
    cli: bool = True,
) -> Any:
    """A dataclass field with its help text and allowed values.

    ``choices`` may be a callable returning the registry's names (read at check time, so a
    registry defined later, or extended by a plug-in, is honoured). ``cli=False`` keeps a
    field out of the generated command-line flags.
    """
    meta = {"help": help, "ge": ge, "gt": gt, "le": le, "lt": lt, "choices": choices, "cli": cli}
    if factory is not None:
        return dataclasses.field(default_factory=factory, metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def field_type(cls: type, name: str) -> Any:
    """The resolved annotation of field ``name`` of dataclass ``cls``."""
    return _hints(cls)[name]


def _optional_inner(tp: Any) -> tuple[bool, Any]:
    """``(True, X)`` for ``X | None`` / ``Optional[X]``, else ``(False, tp)``."""
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(args) == 1 and len(typing.get_args(tp)) == 2:
            return True, args[0]
    return False, tp


def _coerce(where: str, value: Any, tp: Any) -> Any:
    """``value`` checked (and normalised: lists → tuples, dicts → nested dataclasses)
    against annotation ``tp``; raises ConfigError naming ``where``."""
    optional, tp = _optional_inner(tp)
    if value is None:
        if optional:
            return None
        raise ConfigError(f"{where}=None: a value is required")
    if tp is Any:
        return value
    if dataclasses.is_dataclass(tp):
        if isinstance(value, tp):
            return value
        if isinstance(value, Mapping):
            return build(tp, value, where=where)
        raise ConfigError(f"{where}={value!r}: expected a table of {tp.__name__} settings")
    if tp is bool:
        if isinstance(value, bool):
            return value
        raise ConfigError(f"{where}={value!r}: must be true or false")
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}={value!r}: must be an integer")
        return int(value)
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where}={value!r}: must be a number")
        if not math.isfinite(float(value)):
            raise ConfigError(f"{where}={value!r}: must be a finite number")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}={value!r}: must be a string")
        return value
    origin = typing.get_origin(tp)
    if origin is tuple:
        if isinstance(value, (str, bytes)) or not isinstance(value, Iterable):
            raise ConfigError(f"{where}={value!r}: must be a list")
        args = typing.get_args(tp)
        inner = args[0] if args else Any
        items = list(value)
        return tuple(_coerce(f"{where}[{i}]", v, inner) for i, v in enumerate(items))
    if origin is dict or tp is dict:
        if not isinstance(value, Mapping):
            raise ConfigError(f"{where}={value!r}: must be a table/mapping")
        return dict(value)
    return value


def _check_bounds(where: str, value: Any, meta: Mapping[str, Any]) -> None:
    values = value if isinstance(value, tuple) else (value,)
    for v in values:
        if not isinstance(v, (int, float)) or isinstance(v, bool):
            continue
        for key, ok, text in (("ge", lambda a, b: a >= b, ">="), ("gt", lambda a, b: a > b, ">"),
                              ("le", lambda a, b: a <= b, "<="), ("lt", lambda a, b: a < b, "<")):
            bound = meta.get(key)
            if bound is not None and not ok(v, bound):
                raise ConfigError(f"{where}={value!r}: must be {text} {bound:g}")
    choices = meta.get("choices")
    if choices is not None and value is not None:
        allowed = list(choices() if callable(choices) else choices)
        if value not in allowed:
            raise ConfigError(f"{where}={value!r}: must be one of {', '.join(map(str, allowed))}")


def check(obj: Any, where: str = "") -> None:
    """Validate (and normalise in place) every field of a frozen dataclass instance.

    Call from ``__post_init__``. ``where`` prefixes field names in messages (e.g.
    ``"method.options"``)."""
    hints = _hints(type(obj))
    for f in dataclasses.fields(obj):
        name = f"{where}.{f.name}" if where else f.name
        value = _coerce(name, getattr(obj, f.name), hints[f.name])
        _check_bounds(name, value, f.metadata)
        object.__setattr__(obj, f.name, value)


def build(cls: type, mapping: Mapping[str, Any], *, where: str = "") -> Any:
    """``cls(**mapping)`` with unknown keys refused (the message lists the known ones) and
    nested dataclass fields built from nested mappings."""
    if not isinstance(mapping, Mapping):
        raise ConfigError(f"{where or cls.__name__}: expected a table/mapping, got {mapping!r}")
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(mapping) - names)
    if unknown:
        prefix = f"{where}." if where else ""
        raise ConfigError(f"unknown setting(s) {', '.join(prefix + u for u in unknown)}; known: {', '.join(sorted(names))}")
    hints = _hints(cls)
    kwargs = {}
    for k, v in mapping.items():
        _, tp = _optional_inner(hints[k])
        kwargs[k] = build(tp, v, where=f"{where}.{k}" if where else k) if dataclasses.is_dataclass(tp) and isinstance(v, Mapping) else v
    try:
        return cls(**kwargs)
    except TypeError as e:  # a required field missing
        raise ConfigError(f"{where or cls.__name__}: {e}") from None


def to_dict(obj: Any) -> Any:
    """A JSON-ready copy: dataclasses → dicts, tuples → lists, recursively."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: to_dict(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, Mapping):
        return {str(k): to_dict(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_dict(v) for v in obj]
    return obj


def describe(cls: type) -> list[tuple[str, Any, Any, Mapping[str, Any]]]:
    """``(name, annotation, default, metadata)`` per field of ``cls`` (defaults of
    factory fields are built)."""
    hints = _hints(cls)
    out = []
    for f in dataclasses.fields(cls):
        default = f.default if f.default is not _MISSING else (f.default_factory() if f.default_factory is not _MISSING else None)
        out.append((f.name, hints[f.name], default, f.metadata))
    return out
