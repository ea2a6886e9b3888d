"""Run records for the report: every complete run directory under a folder, with the
settings that vary across them, grouped.

Runs are grouped by *(method, acquisition, settings)*, where the settings are the run
settings that vary across the runs present (e.g. ``num_samples``, ``hidden``,
``method_options.subspace_dim``) other than task and seed. A setting varies if two runs
of the same method differ in it, so method options that are constant per method do not
split the groups.
"""

from __future__ import annotations

import os
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np

from ...learning.config import ConfigError, RunConfig, config_from_dict
from ...posteriors import METHODS
from ..rundir import RunDirError, iter_run_dirs, read_run
from ..sweeps.presets import task_label

__all__ = ["RunRecord", "load_results", "GroupKey", "group_runs", "METHOD_NAMES", "method_rank", "factor_label", "group_label",
           "sort_key", "stack_curves", "comparable"]

#: Display names, in the registry's order (PreferenceEKF first).
METHOD_NAMES = {"ekf": "PreferenceEKF", "ensemble": "DeepEnsemble", "dropout": "Dropout", "laplace": "Laplace", "llmcmc": "LLMCMC"}
_IGNORED = ("dataset", "seed", "method", "acquisition", "model_chunk", "state_chunk")

GroupKey = tuple[str, str, tuple]


@dataclass
class RunRecord:
    """One complete run directory."""

    path: Path
    config: RunConfig
    rows: list[dict[str, Any]]
    summary: dict[str, Any]
    task: str
    resolved: dict[str, Any]
    factors: tuple[tuple[str, Any], ...] = ()  # varying settings, filled in by load_results

    @property
    def method(self) -> str:
        return self.config.method.name

    @property
    def acquisition(self) -> str:
        return self.config.acquisition.name

    @property
    def seed(self) -> int:
        return self.config.seed

    def curve(self, key: str = "test_loglik") -> np.ndarray:
        """The per-step values of a metric (NaN where missing or null)."""
        return np.asarray([_number(r.get(key)) for r in self.rows], np.float64)

    def final(self, key: str = "test_loglik") -> float:
        c = self.curve(key)
        return float(c[-1]) if c.size else float("nan")

    @property
    def total_s(self) -> float:
        return _number(self.summary.get("timing", {}).get("total_s"))

    def timing(self, key: str) -> float:
        return _number(self.summary.get("timing", {}).get(key))

    @property
    def num_samples(self) -> int | None:
        m = self.resolved.get("num_samples", self.config.method.num_samples)
        return None if m is None else int(m)


def _number(v: Any) -> float:
    return float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else float("nan")


def _hashable(v: Any) -> Any:
    if isinstance(v, (list, tuple)):
        return tuple(_hashable(x) for x in v)
    if isinstance(v, dict):
        return tuple(sorted((k, _hashable(x)) for k, x in v.items()))
    return v


def sort_key(v: Any) -> tuple:
    """A total order over setting values of mixed types (None, numbers, strings, tuples)."""
    if v is None:
        return (0, "")
    if isinstance(v, bool):
        return (1, int(v))
    if isinstance(v, (int, float)):
        return (2, float(v))
    if isinstance(v, tuple):
        return (3, tuple(sort_key(x) for x in v))
    return (4, str(v))


def _flat_settings(config: RunConfig) -> dict[str, Any]:
    flat = config.flat()
    out = {k: _hashable(v) for k, v in flat.items() if k not in _IGNORED and k != "method_options"}
    for k, v in (flat.get("method_options") or {}).items():
        out[f"method_options.{k}"] = _hashable(v)
    return out


def _record(d: Path, root: Path) -> RunRecord:
    files = read_run(d)
    try:
        config = config_from_dict(files.config, where=str(d / "config.json"))
    except ConfigError as e:
        raise RunDirError(str(e)) from None
    if not files.rows:
        raise RunDirError(f"{d / 'metrics.json'}: field 'rows' is empty")
    resolved = files.config.get("resolved") if isinstance(files.config.get("resolved"), dict) else {}
    return RunRecord(d, config, files.rows, files.summary or {}, task_label(config.task.dataset), resolved)


def load_results(results_dir: str | os.PathLike) -> list[RunRecord]:
    """Every complete run directory under ``results_dir``, with its varying settings."""
    root = Path(results_dir)
    runs = [_record(d, root) for d in iter_run_dirs(root)]
    flat = [_flat_settings(r.config) for r in runs]
    keys = sorted({k for f in flat for k in f})
    by_method: dict[str, list[dict]] = defaultdict(list)
    for r, f in zip(runs, flat):
        by_method[r.method].append(f)
    missing = object()
    varying = [k for k in keys if any(len({f.get(k, missing) for f in fs}) > 1 for fs in by_method.values())]
    for r, f in zip(runs, flat):
        r.factors = tuple((k, f[k]) for k in varying if k in f)
    return runs


def method_rank(m: str) -> int:
    order = list(METHODS)
    return order.index(m) if m in order else len(order)


def _acq_rank(a: str) -> tuple[int, str]:
    return (1 if a == "random" else 0, a)


def fmt_value(v: Any) -> str:
    if isinstance(v, tuple):
        return "x".join(fmt_value(x) for x in v)
    if isinstance(v, float):
        return f"{v:g}"
    return str(v)


def factor_label(factors: Sequence[tuple[str, Any]]) -> str:
    return ", ".join(f"{k.replace('method_options.', '')}={fmt_value(v)}" for k, v in factors)


def group_label(method: str, acq: str, factors: Sequence[tuple[str, Any]]) -> str:
    s = f"{METHOD_NAMES.get(method, method)} / {acq}"
    return f"{s} · {factor_label(factors)}" if factors else s


def group_runs(runs: Iterable[RunRecord]) -> dict[GroupKey, list[RunRecord]]:
    """Runs by (method, acquisition, varying settings), in display order."""
    g: dict[GroupKey, list[RunRecord]] = defaultdict(list)
    for r in runs:
        g[(r.method, r.acquisition, r.factors)].append(r)
    return dict(sorted(g.items(), key=lambda kv: (method_rank(kv[0][0]), sort_key(kv[0][2]), _acq_rank(kv[0][1]))))


def stack_curves(curves: list[np.ndarray]) -> np.ndarray:
    """``[runs, steps]`` with NaN padding for shorter runs."""
    n = max(len(c) for c in curves)
    out = np.full((len(curves), n), np.nan)
    for i, c in enumerate(curves):
        out[i, : len(c)] = c
    return out


def comparable(factors: tuple) -> tuple:
    """Settings shared by methods (method options left out)."""
    return tuple((k, v) for k, v in factors if not k.startswith("method_options."))
