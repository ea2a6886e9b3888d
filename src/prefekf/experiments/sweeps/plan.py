"""Planning a sweep: every run's config and its deterministic directory.

Every run gets a directory under ``RESULTS_DIR/runs/``::

    runs/<task>/<method>_<acquisition>[_<axis>-<value>…]_seed<seed>_<hash8>

where ``hash8`` is the first 8 hex digits of the SHA-1 of the run's full config, so any
change of a setting gives a new directory and re-running the same sweep finds the same
ones. Every config is validated here, before anything runs.
"""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
import json
from dataclasses import dataclass
from typing import Any

from ...learning.config import ConfigError, RunConfig, resolve_flat
from ...learning.image_task import check_image_method_early
from ...posteriors import METHODS
from ..rundir import json_safe
from .presets import canonical_task, task_label
from .spec import SweepSpec, fmt_value

__all__ = ["PlannedRun", "plan", "RESULTS_SUBDIR"]

RESULTS_SUBDIR = "runs"
_AXIS_SHORT = {"num_samples": "M", "subspace_dim": "d", "segment_length": "L"}
#: Paths the sweep's own dimensions set (tasks, seeds, methods, acquisitions).
_DIMENSIONS = {("task", "dataset"), ("seed",), ("method", "name"), ("acquisition", "name")}


@dataclass(frozen=True)
class PlannedRun:
    """One run of a sweep: its directory (relative to RESULTS_DIR), config and the
    settings that vary across the grid."""

    run_id: str
    config: RunConfig
    settings: dict[str, Any]


def _option_names(method: str) -> set[str]:
    if method not in METHODS:
        raise ConfigError(f"methods: unknown posterior method {method!r}; known: {', '.join(sorted(METHODS))}")
    names = {f.name for f in dataclasses.fields(METHODS[method][1])}
    return names | ({"num_samples"} if method == "ensemble" else set())


def _option_of(key: str) -> str | None:
    """The method option a setting key names (``method_options.X``, ``subspace_dim``), or None."""
    path = resolve_flat(key)
    return path[2] if path[:2] == ("method", "options") and len(path) > 2 else None


def _check_keys(spec: SweepSpec, option_names: dict[str, set[str]]) -> None:
    keys = [k for k in spec.base if k not in ("method_options",)] + list(spec.grid)
    opts = list(spec.base.get("method_options", {})) + [o for k in keys if (o := _option_of(k))]
    for key in keys:
        if resolve_flat(key) in _DIMENSIONS:
            raise ConfigError(f"{key!r}: set by the sweep's own lists (tasks, seeds, methods, acquisitions), not by base or grid")
    for opt in opts:
        if not any(opt in names for names in option_names.values()):
            known = sorted(set().union(*option_names.values()))
            raise ConfigError(f"method option {opt!r}: not an option of any method in this sweep ({', '.join(spec.methods)}); "
                              f"options: {', '.join(known)}")
    for m in spec.method_overrides:
        if m not in option_names:
            raise ConfigError(f"method_overrides.{m}: method not in this sweep's methods {list(spec.methods)}")


def plan(spec: SweepSpec) -> list[PlannedRun]:
    """Every run of the sweep, in execution order (seed, task, method, extra axes,
    acquisition), without duplicates. Validates every config up front (ConfigError /
    DatasetError naming the field or task)."""
    from ...maths.scoring.acquisition import ACQUISITIONS

    for a in spec.all_acquisitions:
        if a not in ACQUISITIONS:
            raise ConfigError(f"acquisitions: unknown acquisition {a!r}; known: {', '.join(sorted(ACQUISITIONS))}")
    option_names = {m: _option_names(m) for m in spec.methods}
    _check_keys(spec, option_names)
    tasks = [canonical_task(t) for t in spec.tasks]
    axes = list(spec.grid)
    runs: dict[str, PlannedRun] = {}
    for seed in spec.seeds:
        for dataset in tasks:
            for method in spec.methods:
                for values in itertools.product(*(spec.grid[a] for a in axes)):
                    for acq in spec.all_acquisitions:
                        p = _planned(spec, dataset, seed, method, acq, dict(zip(axes, values)), option_names[method])
                        runs.setdefault(p.run_id, p)
    return list(runs.values())


def _planned(spec: SweepSpec, dataset: str, seed: int, method: str, acq: str, axis_values: dict[str, Any],
             option_names: set[str]) -> PlannedRun:
    settings: dict[str, Any] = {}
    opts = {k: v for k, v in spec.base.get("method_options", {}).items() if k in option_names}
    applied: dict[str, Any] = {}

    def put(key: str, value: Any, *, strict: bool = False) -> bool:
        opt = _option_of(key)
        if opt is None:
            settings[key] = value
            return True
        if opt in option_names:
            path = resolve_flat(key)[3:]  # a nested option (method_options.sgd.learning_rate)
            if not path:
                opts[opt] = value
                return True
            node = opts[opt] = dict(opts[opt]) if isinstance(opts.get(opt), dict) else {}
            for p in path[:-1]:
                node[p] = dict(node[p]) if isinstance(node.get(p), dict) else {}
                node = node[p]
            node[path[-1]] = value
            return True
        if strict:
            raise ConfigError(f"method_overrides.{method}: unknown option {opt!r} for method {method!r}; "
                              f"options: {', '.join(sorted(option_names))}")
        return False

    for k, v in spec.base.items():
        if k != "method_options":
            put(k, v)
    for axis, value in axis_values.items():
        if put(axis, value):
            applied[axis] = value
    over = dict(spec.method_overrides.get(method, {}))
    for k, v in over.pop("method_options", {}).items():
        put(f"method_options.{k}", v, strict=True)
    for k, v in over.items():
        put(k, v, strict=True)
    if isinstance(settings.get("hidden"), int):
        settings["hidden"] = (settings["hidden"],)
    config = RunConfig(dataset=dataset, seed=seed, method=method, acquisition=acq, method_options=opts, **settings)
    check_image_method_early(config)  # Laplace / LLMCMC on image data: refused before any dataset is prepared
    digest = hashlib.sha1(json.dumps(json_safe(config.identity()), sort_keys=True).encode()).hexdigest()[:8]
    label = task_label(dataset)
    parts = [method, acq] + [f"{_AXIS_SHORT.get(a.split('.')[-1], a.split('.')[-1])}-{fmt_value(v)}" for a, v in applied.items()]
    run_id = f"{label}/{'_'.join(parts)}_seed{seed}_{digest}"
    return PlannedRun(run_id, config, json_safe({"task": label, "dataset": dataset, "method": method, "acquisition": acq,
                                                  "seed": seed, **applied}))
