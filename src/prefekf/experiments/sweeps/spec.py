"""A sweep's specification: the grid, sweep files, seeds, and merging (presets, then the
file, then flags).

A :class:`SweepSpec` is a grid over tasks × seeds × methods × acquisition functions, plus
optional extra axes over any run setting — flat names (``num_samples``, ``hidden``,
``subspace_dim``), dotted paths (``task.pool_size``) or method options
(``method_options.update_steps``, as in :mod:`prefekf.learning.config`) — and base settings
applied to every run. **Random querying is part of the grid by default**: ``methods=["ekf"]``
with ``acquisitions=["infogain"]`` yields an InfoGain run *and* a random run per task and
seed, unless ``include_random=False``.
"""

from __future__ import annotations

import dataclasses
import os
import json
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

from ...common.extras import require
from ...learning.config import ConfigError

__all__ = ["SweepSpec", "load_spec_file", "parse_seeds", "merge_spec", "spec_summary", "fmt_value", "SPEC_KEYS"]

SPEC_KEYS = ("name", "preset", "paper_scale", "soar_root", "tasks", "seeds", "methods", "acquisitions",
             "include_random", "base", "grid", "method_overrides")


@dataclass(frozen=True)
class SweepSpec:
    """A grid of runs.

    Attributes:
        tasks: dataset names or paths (``"default"`` = the default built-in task).
        seeds: run seeds.
        methods: posterior methods.
        acquisitions: acquisition functions; ``"random"`` is added unless
            ``include_random`` is false.
        include_random: add random querying to every method's grid.
        base: run settings applied to every run, by flat name or dotted path (method
            options a method does not have are left out for that method; an option no
            method has is an error).
        grid: extra axes, ``{setting: [values, …]}`` (flat names, dotted paths,
            ``method_options.KEY``); the runs are the product of all axes.
        method_overrides: ``{method: {field: value}}`` applied to that method's runs only
            (strict: an unknown option is an error).
        name: the preset or sweep name (recorded in sweep.json).
        paper_scale: whether the preset was built at the paper's scale.
    """

    tasks: tuple[str, ...] = ("default",)
    seeds: tuple[int, ...] = (0,)
    methods: tuple[str, ...] = ("ekf",)
    acquisitions: tuple[str, ...] = ("infogain",)
    include_random: bool = True
    base: Mapping[str, Any] = field(default_factory=dict)
    grid: Mapping[str, tuple] = field(default_factory=dict)
    method_overrides: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)
    name: str = "custom"
    paper_scale: bool = False

    def __post_init__(self) -> None:
        object.__setattr__(self, "tasks", tuple(str(t) for t in self.tasks))
        object.__setattr__(self, "seeds", tuple(_as_int(s, "seeds") for s in self.seeds))
        object.__setattr__(self, "methods", tuple(self.methods))
        object.__setattr__(self, "acquisitions", tuple(self.acquisitions))
        object.__setattr__(self, "grid", {k: tuple(v) for k, v in dict(self.grid).items()})
        object.__setattr__(self, "base", dict(self.base))
        object.__setattr__(self, "method_overrides", {k: dict(v) for k, v in dict(self.method_overrides).items()})
        for name in ("tasks", "seeds", "methods", "acquisitions"):
            if not getattr(self, name):
                raise ConfigError(f"sweep {name}: must not be empty")
        negative = [s for s in self.seeds if s < 0]
        if negative:
            raise ConfigError(f"sweep seeds: {negative[0]} is negative; seeds must be >= 0")
        for k, v in self.grid.items():
            if not v:
                raise ConfigError(f"sweep grid axis {k!r}: needs at least one value")

    @property
    def all_acquisitions(self) -> tuple[str, ...]:
        acq = tuple(dict.fromkeys(self.acquisitions))
        return acq + ("random",) if self.include_random and "random" not in acq else acq

    def replace(self, **changes: Any) -> "SweepSpec":
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["grid"] = {k: [list(x) if isinstance(x, tuple) else x for x in v] for k, v in self.grid.items()}
        return d


def load_spec_file(path: str | os.PathLike) -> dict[str, Any]:
    """Read a sweep file (``.toml``, ``.yaml``/``.yml`` or ``.json``) into a dict of
    :func:`resolve_spec` arguments. Keys: ``name``, ``preset``, ``paper_scale``,
    ``soar_root``, ``tasks``, ``seeds``, ``methods``, ``acquisitions``,
    ``include_random``, and tables ``base``, ``grid``, ``method_overrides``."""
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"{p}: sweep file not found")
    text = p.read_text()
    try:
        if p.suffix.lower() == ".toml":
            import tomllib

            d = tomllib.loads(text)
        elif p.suffix.lower() in (".yaml", ".yml"):
            yaml = require("yaml", "sweeps", "reading a YAML sweep file")

            d = yaml.safe_load(text) or {}
        elif p.suffix.lower() == ".json":
            d = json.loads(text)
        else:
            raise ConfigError(f"{p}: unknown sweep file type (use .toml, .yaml, .yml or .json)")
    except ConfigError:
        raise
    except Exception as e:  # tomllib.TOMLDecodeError, yaml.YAMLError, json.JSONDecodeError
        raise ConfigError(f"{p}: cannot parse ({type(e).__name__}: {e})") from e
    if not isinstance(d, dict):
        raise ConfigError(f"{p}: expected a table/mapping at the top level")
    unknown = sorted(set(d) - set(SPEC_KEYS))
    if unknown:
        raise ConfigError(f"{p}: unknown key(s) {unknown}; known: {list(SPEC_KEYS)}")
    for key in ("base", "grid", "method_overrides"):
        if key in d and not isinstance(d[key], dict):
            raise ConfigError(f"{p}: field '{key}' must be a table/mapping")
    for key in ("tasks", "methods", "acquisitions"):
        if key in d and isinstance(d[key], str):
            d[key] = [d[key]]
        if key in d and not (isinstance(d[key], list) and d[key] and all(isinstance(x, str) for x in d[key])):
            raise ConfigError(f"{p}: field '{key}' must be a non-empty list of strings, got {d[key]!r}")
    for key in ("include_random", "paper_scale"):
        if key in d and not isinstance(d[key], bool):
            raise ConfigError(f"{p}: field '{key}' must be true or false, got {d[key]!r}")
    if "seeds" in d:
        try:
            d["seeds"] = parse_seeds(d["seeds"])
        except ConfigError as e:
            raise ConfigError(f"{p}: field 'seeds': {e}") from e
    if "grid" in d:
        for k, v in d["grid"].items():
            if not isinstance(v, list):
                raise ConfigError(f"{p}: field 'grid.{k}' must be a list of values")
    d["_source"] = str(p)
    return d


def parse_seeds(x: Any) -> tuple[int, ...]:
    """Seeds from an int ``n`` (→ 0…n−1, files only), a list, or strings like ``"0"``,
    ``"0-11"`` (inclusive range) or ``"0,1,2"``."""
    if isinstance(x, bool):
        raise ConfigError(f"{x!r}: not a seed")
    if isinstance(x, int):
        return tuple(range(x))
    items = [x] if isinstance(x, str) else list(x)
    out: list[int] = []
    for it in items:
        if isinstance(it, int) and not isinstance(it, bool):
            out.append(it)
            continue
        for part in str(it).split(","):
            part = part.strip()
            if not part:
                continue
            m = re.fullmatch(r"(\d+)\s*(?:-|\.\.)\s*(\d+)", part)
            if m:
                lo, hi = int(m.group(1)), int(m.group(2))
                if hi < lo:
                    raise ConfigError(f"seed range {part!r}: end before start")
                out.extend(range(lo, hi + 1))
            else:
                out.append(_as_int(part, "seeds"))
    return tuple(dict.fromkeys(out))


def merge_spec(spec: SweepSpec, d: Mapping[str, Any]) -> SweepSpec:
    """``spec`` with the settings of ``d`` (a sweep file's or the flags') applied: lists
    replace, ``base`` merges key by key (``method_options`` too), ``grid`` axis by axis."""
    changes: dict[str, Any] = {}
    for key in ("tasks", "seeds", "methods", "acquisitions", "include_random"):
        if d.get(key) is not None:
            changes[key] = d[key]
    if d.get("base"):
        base = dict(spec.base)
        for k, v in d["base"].items():
            if k == "method_options":
                if not isinstance(v, dict):
                    raise ConfigError(f"base.method_options={v!r}: must be a table/mapping")
                base["method_options"] = {**base.get("method_options", {}), **v}
            else:
                base[k] = v
        changes["base"] = base
    if d.get("grid"):
        changes["grid"] = {**spec.grid, **d["grid"]}
    if d.get("method_overrides"):
        mo = {k: dict(v) for k, v in spec.method_overrides.items()}
        for m, v in d["method_overrides"].items():
            if not isinstance(v, dict):
                raise ConfigError(f"method_overrides.{m}: must be a table/mapping")
            mo[m] = {**mo.get(m, {}), **v}
        changes["method_overrides"] = mo
    return spec.replace(**changes) if changes else spec


def _as_int(x: Any, name: str) -> int:
    """An integer (integer-valued floats included), else ConfigError naming ``name``."""
    if isinstance(x, bool):
        raise ConfigError(f"{name}: {x!r} is not an integer")
    try:
        if isinstance(x, float) and not x.is_integer():
            raise ValueError
        return int(x)
    except (TypeError, ValueError):
        raise ConfigError(f"{name}: {x!r} is not an integer") from None


def spec_summary(spec: SweepSpec) -> str:
    """One line describing the grid (for the CLI and the report)."""
    parts = [f"{len(spec.tasks)} task(s)", f"{len(spec.seeds)} seed(s)", f"methods {', '.join(spec.methods)}",
             f"acquisitions {', '.join(spec.all_acquisitions)}"]
    parts += [f"{k} ∈ {{{', '.join(fmt_value(v) for v in vals)}}}" for k, vals in spec.grid.items()]
    return " × ".join(parts)


def fmt_value(v: Any) -> str:
    """A setting's value in a file name or a grid label (``[64, 64]`` → ``64x64``)."""
    if isinstance(v, (list, tuple)):
        return "x".join(fmt_value(x) for x in v)
    if isinstance(v, float):
        return f"{v:g}"
    return re.sub(r"[^A-Za-z0-9.+-]+", "-", str(v))
