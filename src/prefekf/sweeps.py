"""Experiment sweeps: a grid of runs, executed on Ray (or in-process), resumable.

A :class:`SweepSpec` is a grid over tasks × seeds × methods × acquisition functions, plus
optional extra axes over any :class:`~prefekf.config.RunConfig` field (``num_samples``,
``hidden``, ``subspace_dim``, ``subspace``, ``warmup``, …) or method option
(``method_options.update_steps``), and base settings applied to every run.

**Random querying is part of the grid by default**: ``methods=["ekf"]`` with
``acquisitions=["infogain"]`` yields an InfoGain run *and* a random-querying run per task
and seed, unless ``include_random=False`` (``--no-random``).

Every run gets a deterministic directory under ``RESULTS_DIR/runs/``::

    runs/<task>/<method>_<acquisition>[_<axis>-<value>…]_seed<seed>_<hash8>

where ``hash8`` is the first 8 hex digits of the SHA-1 of the run's full config, so any
change of a setting gives a new directory, and re-running the same sweep finds the same
ones. Each run directory is written atomically by :func:`prefekf.runs.write_run` (temp
sibling, then rename), so it is complete (all of :data:`prefekf.runs.RUN_FILES`) or
absent. On (re-)start a sweep skips complete runs, deletes leftover temp siblings and
incomplete directories, and runs the rest; a killed process or worker loses only the runs
in flight. Only one sweep process should drive a given RESULTS_DIR at a time.

Execution: ``backend="ray"`` runs one Ray task per run (``num_cpus=cpus_per_run``) on a
local Ray instance, or on an existing cluster with ``address=...``; ``backend="serial"``
runs them one after another in this process (debugging, tests). Both share the planning
(skip/resume) and result handling. A Python exception in a run is caught in the worker
and returned as its traceback; a crashed worker process (killed, out of memory) is retried
by Ray ``max_retries`` times (default 1) and then recorded as failed. Failures go to
``RESULTS_DIR/failures.json`` and never stop the sweep. ``RESULTS_DIR/sweep.json`` records
the spec, machine, date, Ray address and counts.

Presets (:func:`preset`) are named after the paper's experiments (SPEC §6).
"""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
import json
import os
import platform
import re
import shutil
import socket
import tempfile
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping, Sequence

from .config import ConfigError, RunConfig

__all__ = [
    "SweepSpec",
    "PlannedRun",
    "SweepResult",
    "PRESETS",
    "preset",
    "load_spec_file",
    "resolve_spec",
    "plan",
    "run_sweep",
    "is_complete",
    "task_label",
    "canonical_task",
    "find_soar_tasks",
    "SAME_COMPUTE_UPDATE_STEPS",
]

ALL_METHODS = ("ekf", "ensemble", "dropout", "laplace", "llmcmc")
BASELINES = ("ensemble", "dropout", "laplace", "llmcmc")
SMALL_TASKS = ("halfcheetah-mixed", "hopper-mixed", "walker2d-mixed")
SMALL_SEEDS = (0, 1, 2)
PAPER_SEEDS = tuple(range(12))
#: Small CPU scale: every run a few minutes at most on 2 cores (paper scale: RunConfig defaults).
SMALL_BASE: dict[str, Any] = {"budget": 20, "pool_size": 3000, "test_size": 1000}
#: ``same-compute`` preset: gradient steps per label for the baselines (default 420), cut
#: to roughly the cost of one iterated-EKF update (SPEC §6.4).
SAME_COMPUTE_UPDATE_STEPS = 20
RESULTS_SUBDIR = "runs"
_AXIS_SHORT = {"num_samples": "M", "subspace_dim": "d", "segment_length": "L"}
_SPEC_KEYS = ("name", "preset", "paper_scale", "soar_root", "tasks", "seeds", "methods", "acquisitions",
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
        base: RunConfig fields applied to every run (``method_options`` keys that a method
            does not have are left out for that method; a key no method has is an error).
        grid: extra axes, ``{field: [values, …]}`` over RunConfig fields or
            ``method_options.KEY``; the runs are the product of all axes.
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
        for k, v in self.grid.items():
            if not v:
                raise ConfigError(f"sweep grid axis {k!r}: needs at least one value")

    @property
    def all_acquisitions(self) -> tuple[str, ...]:
        acq = tuple(dict.fromkeys(self.acquisitions))
        return acq + ("random",) if self.include_random and "random" not in acq else acq

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["grid"] = {k: [list(x) if isinstance(x, tuple) else x for x in v] for k, v in self.grid.items()}
        return _jsonable(d)

    def replace(self, **changes: Any) -> "SweepSpec":
        return dataclasses.replace(self, **changes)


@dataclass(frozen=True)
class PlannedRun:
    """One run of a sweep: its directory (relative to RESULTS_DIR), config and the
    settings that vary across the grid."""

    run_id: str
    config: RunConfig
    settings: dict[str, Any]


@dataclass
class SweepResult:
    """What :func:`run_sweep` returns."""

    out: Path
    planned: list[PlannedRun]
    counts: dict[str, int]
    failures: list[dict[str, Any]]
    ray_address: str | None = None


# ---------------------------------------------------------------------------- tasks


def canonical_task(task: str) -> str:
    """Built-in names lower-cased with ``default`` resolved; paths made absolute.

    Raises DatasetError (naming the task) if it is neither a built-in name nor a path.
    """
    from .datasets import DEFAULT_TASK, detect_kind

    kind = detect_kind(task)
    if kind == "builtin":
        key = task.strip().lower()
        return DEFAULT_TASK if key == "default" else key
    return str(Path(task).expanduser().resolve())


def task_label(dataset: str) -> str:
    """A short, file-name-safe label for a task: the built-in name, or the file stem /
    folder name of a dataset path (for SOAR, the task folder's name)."""
    from .datasets import DEFAULT_TASK

    key = str(dataset).strip()
    if key.lower() == "default":
        key = DEFAULT_TASK
    p = Path(key)
    name = p.stem if p.suffix.lower() in (".hdf5", ".h5") else p.name
    name = re.sub(r"[^A-Za-z0-9._-]+", "-", name).strip("-.") or "task"
    return name[:60]


def find_soar_tasks(root: str | os.PathLike) -> list[str]:
    """Every SOAR task folder (with ``success/`` and ``failure/``) under ``root``, up to
    three levels deep (``<scene>/<task>/``), sorted."""
    from .datasets import is_soar_dir

    root = Path(root).expanduser()
    found: list[str] = []
    for depth in range(0, 4):
        for p in sorted(root.glob("/".join(["*"] * depth)) if depth else [root]):
            if p.is_dir() and is_soar_dir(p):
                found.append(str(p.resolve()))
    return sorted(dict.fromkeys(found))


def default_soar_root() -> Path | None:
    """``$PREFEKF_SOAR_ROOT``, else ``../shared/data/soar`` from the working directory or
    from this repository, whichever exists."""
    env = os.environ.get("PREFEKF_SOAR_ROOT")
    candidates = [Path(env)] if env else []
    candidates += [Path("../shared/data/soar"), Path(__file__).resolve().parents[3] / "shared" / "data" / "soar"]
    for c in candidates:
        if c.is_dir():
            return c.resolve()
    return None


# ---------------------------------------------------------------------------- presets


def _preset_main(scale: dict) -> dict:
    return dict(methods=ALL_METHODS, acquisitions=("infogain",))


def _preset_acquisition(scale: dict) -> dict:
    return dict(methods=ALL_METHODS, acquisitions=("disagreement", "entropy"))


def _preset_same_m(scale: dict) -> dict:
    return dict(methods=ALL_METHODS, acquisitions=("infogain",), base={"num_samples": 5})


def _preset_same_compute(scale: dict) -> dict:
    return dict(methods=ALL_METHODS, acquisitions=("infogain",),
                method_overrides={m: {"method_options": {"update_steps": SAME_COMPUTE_UPDATE_STEPS}} for m in BASELINES})


def _preset_no_warmup(scale: dict) -> dict:
    return dict(methods=ALL_METHODS, acquisitions=("infogain",), base={"warmup": 0, "subspace": "random"})


def _preset_scaling_m(scale: dict) -> dict:
    ms = (5, 15, 30, 50, 75, 100, 150) if scale["paper"] else (5, 15, 30, 50)
    return dict(tasks=("walker2d-mixed",), methods=("ekf", "ensemble", "dropout"), acquisitions=("infogain",),
                include_random=False, grid={"num_samples": ms})


def _preset_scaling_params(scale: dict) -> dict:
    widths = (32, 64, 128, 256, 512, 1024) if scale["paper"] else (32, 128, 512)
    hidden = tuple((w,) * depth for depth in (2, 3) for w in widths)
    return dict(tasks=("walker2d-mixed",), methods=("ekf", "ensemble", "dropout"), acquisitions=("infogain",),
                include_random=False, grid={"hidden": hidden})


def _preset_subspace_ablation(scale: dict) -> dict:
    dims = (10, 25, 50, 100, 200, 400) if scale["paper"] else (10, 50, 200)
    return dict(methods=("ekf",), acquisitions=("infogain",), include_random=False,
                grid={"subspace_dim": dims, "subspace": ("svd", "random")})


def _preset_calibration(scale: dict) -> dict:
    # Every run records ECE, Brier and the final reliability diagram; this is the main grid,
    # so a calibration report can reuse the main preset's RESULTS_DIR (all runs are skipped).
    return dict(methods=ALL_METHODS, acquisitions=("infogain",))


def _preset_soar(scale: dict) -> dict:
    root = scale["soar_root"] or default_soar_root()
    if root is None:
        raise ConfigError("preset 'soar': no SOAR root given (--soar-root) and ../shared/data/soar not found")
    tasks = find_soar_tasks(root)
    if not tasks:
        raise ConfigError(f"preset 'soar': {root}: no SOAR task folders (with success/ and failure/) found")
    # SOAR pools are small (every success × failure pair); let the data cap pool and test.
    base = {} if scale["paper"] else {"budget": SMALL_BASE["budget"]}
    return dict(tasks=tuple(tasks), methods=ALL_METHODS, acquisitions=("infogain",), base=base, _replace_base=True)


PRESETS: dict[str, Callable[[dict], dict]] = {
    "main": _preset_main,
    "acquisition": _preset_acquisition,
    "same-m": _preset_same_m,
    "same-compute": _preset_same_compute,
    "no-warmup": _preset_no_warmup,
    "scaling-m": _preset_scaling_m,
    "scaling-params": _preset_scaling_params,
    "subspace-ablation": _preset_subspace_ablation,
    "calibration": _preset_calibration,
    "soar": _preset_soar,
}


def preset(name: str, *, paper_scale: bool = False, soar_root: str | os.PathLike | None = None) -> SweepSpec:
    """The sweep of one of the paper's experiments (SPEC §6).

    Small CPU scale (default): built-in tasks halfcheetah-mixed, hopper-mixed,
    walker2d-mixed, seeds 0–2, and :data:`SMALL_BASE` (budget 20, pool 3,000, test 1,000
    pairs). Paper scale: 12 seeds and the RunConfig defaults (budget 60, pool 150,000,
    test 3,000). Scaling presets use walker2d-mixed only and active querying only.
    """
    if name not in PRESETS:
        raise ConfigError(f"preset={name!r}: unknown; presets: {', '.join(PRESETS)}")
    parts = PRESETS[name]({"paper": paper_scale, "soar_root": soar_root})
    replace_base = parts.pop("_replace_base", False)
    base = {} if paper_scale else dict(SMALL_BASE)
    base = dict(parts.pop("base", {})) if replace_base else {**base, **parts.pop("base", {})}
    parts.setdefault("tasks", SMALL_TASKS)
    return SweepSpec(seeds=PAPER_SEEDS if paper_scale else SMALL_SEEDS, base=base, name=name,
                     paper_scale=paper_scale, **parts)


# ---------------------------------------------------------------------------- spec files and merging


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
            import yaml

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
    unknown = sorted(set(d) - set(_SPEC_KEYS))
    if unknown:
        raise ConfigError(f"{p}: unknown key(s) {unknown}; known: {list(_SPEC_KEYS)}")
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


def resolve_spec(
    *,
    preset_name: str | None = None,
    paper_scale: bool | None = None,
    spec_file: str | os.PathLike | None = None,
    soar_root: str | os.PathLike | None = None,
    tasks: Sequence[str] | None = None,
    seeds: Sequence[int] | None = None,
    methods: Sequence[str] | None = None,
    acquisitions: Sequence[str] | None = None,
    include_random: bool | None = None,
    base: Mapping[str, Any] | None = None,
    grid: Mapping[str, Sequence[Any]] | None = None,
    method_options: Mapping[str, Any] | None = None,
) -> SweepSpec:
    """Build a spec: a preset (from ``preset_name`` or the file's ``preset``), then the
    sweep file's settings, then the explicit arguments (flags) — later ones win. ``base``
    is merged key by key (``method_options`` too), ``grid`` axis by axis."""
    file_d: dict[str, Any] = load_spec_file(spec_file) if spec_file is not None else {}
    source = file_d.pop("_source", None)
    name = preset_name or file_d.get("preset")
    scale = bool(paper_scale if paper_scale is not None else file_d.get("paper_scale", False))
    root = soar_root if soar_root is not None else file_d.get("soar_root")
    spec = preset(name, paper_scale=scale, soar_root=root) if name else SweepSpec(paper_scale=scale)
    if file_d.get("name"):
        spec = spec.replace(name=str(file_d["name"]))
    try:
        spec = _merge(spec, file_d)
    except ConfigError as e:
        raise ConfigError(f"{source}: {e}") if source else e
    flags: dict[str, Any] = {"tasks": tasks, "seeds": seeds, "methods": methods, "acquisitions": acquisitions,
                             "include_random": include_random, "base": dict(base or {}), "grid": dict(grid or {})}
    if method_options:
        flags["base"]["method_options"] = dict(method_options)
    return _merge(spec, flags)


def _merge(spec: SweepSpec, d: Mapping[str, Any]) -> SweepSpec:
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


# ---------------------------------------------------------------------------- planning


def _method_option_names(method: str) -> set[str]:
    from .posteriors import METHODS

    if method not in METHODS:
        raise ConfigError(f"methods: unknown posterior method {method!r}; known: {sorted(METHODS)}")
    return {f.name for f in dataclasses.fields(METHODS[method][1])}


def plan(spec: SweepSpec) -> list[PlannedRun]:
    """Every run of the sweep, in execution order (seed, task, method, extra axes,
    acquisition), without duplicates. Validates every config up front (ConfigError /
    DatasetError naming the field or task)."""
    from .acquisition import ACQUISITIONS

    for a in spec.all_acquisitions:
        if a not in ACQUISITIONS:
            raise ConfigError(f"acquisitions: unknown acquisition {a!r}; known: {sorted(ACQUISITIONS)}")
    option_names = {m: _method_option_names(m) for m in spec.methods}
    for m in spec.method_overrides:
        if m not in option_names:
            raise ConfigError(f"method_overrides.{m}: method not in this sweep's methods {list(spec.methods)}")
    shared_opts = dict(spec.base.get("method_options", {}))
    axis_opts = [k.split(".", 1)[1] for k in spec.grid if k.startswith("method_options.")]
    for key in list(shared_opts) + axis_opts:
        if not any(key in names for names in option_names.values()):
            known = sorted(set().union(*option_names.values()))
            raise ConfigError(f"method option {key!r}: not an option of any method in this sweep "
                              f"({', '.join(spec.methods)}); options: {known}")
    fields = {f.name for f in dataclasses.fields(RunConfig)}
    for k in list(spec.base) + [k for k in spec.grid if not k.startswith("method_options.")]:
        if k not in fields or k in ("dataset", "seed", "method", "acquisition"):
            raise ConfigError(f"{k!r}: not a run setting a sweep can set (known: {sorted(fields - {'dataset', 'seed', 'method', 'acquisition'})})")
    tasks = [(t, canonical_task(t)) for t in spec.tasks]
    axes = list(spec.grid)
    runs: dict[str, PlannedRun] = {}
    for seed in spec.seeds:
        for task, dataset in tasks:
            for method in spec.methods:
                for values in itertools.product(*(spec.grid[a] for a in axes)):
                    for acq in spec.all_acquisitions:
                        p = _planned(spec, dataset, seed, method, acq, dict(zip(axes, values)), option_names[method])
                        runs.setdefault(p.run_id, p)
    return list(runs.values())


def _planned(spec: SweepSpec, dataset: str, seed: int, method: str, acq: str, axis_values: dict[str, Any],
             option_names: set[str]) -> PlannedRun:
    d = {k: v for k, v in spec.base.items() if k != "method_options"}
    opts = {k: v for k, v in spec.base.get("method_options", {}).items() if k in option_names}
    applied: dict[str, Any] = {}
    for axis, value in axis_values.items():
        if axis.startswith("method_options."):
            key = axis.split(".", 1)[1]
            if key in option_names:
                opts[key] = value
                applied[axis] = value
        else:
            d[axis] = value
            applied[axis] = value
    over = dict(spec.method_overrides.get(method, {}))
    for k, v in over.pop("method_options", {}).items():
        if k not in option_names:
            raise ConfigError(f"method_overrides.{method}.method_options: unknown option {k!r} for method "
                              f"{method!r}; options: {sorted(option_names)}")
        opts[k] = v
    d.update(over)
    d.update(dataset=dataset, seed=seed, method=method, acquisition=acq, method_options=opts)
    if "hidden" in d:
        d["hidden"] = tuple(d["hidden"]) if not isinstance(d["hidden"], int) else (d["hidden"],)
    try:
        config = RunConfig.from_dict(d)
    except TypeError as e:
        raise ConfigError(f"run settings: {e}") from e
    digest = hashlib.sha1(json.dumps(_jsonable(config.to_dict()), sort_keys=True).encode()).hexdigest()[:8]
    label = task_label(dataset)
    parts = [method, acq] + [f"{_AXIS_SHORT.get(a.split('.')[-1], a.split('.')[-1])}-{_fmt(v)}" for a, v in applied.items()]
    run_id = f"{label}/{'_'.join(parts)}_seed{seed}_{digest}"
    settings = {"task": label, "dataset": dataset, "method": method, "acquisition": acq, "seed": seed, **applied}
    return PlannedRun(run_id, config, _jsonable(settings))


def _fmt(v: Any) -> str:
    if isinstance(v, (list, tuple)):
        return "x".join(_fmt(x) for x in v)
    if isinstance(v, float):
        return f"{v:g}"
    return re.sub(r"[^A-Za-z0-9.+-]+", "-", str(v))


def is_complete(run_dir: str | os.PathLike) -> bool:
    """A run directory with every file of :data:`prefekf.runs.RUN_FILES`."""
    from .runs import RUN_FILES

    p = Path(run_dir)
    return p.is_dir() and all((p / f).is_file() for f in RUN_FILES)


def _clean_leftovers(run_dir: Path) -> bool:
    """Delete temp siblings ``.NAME.partial-*`` / ``.NAME.old-*`` left by a killed write,
    and the directory itself if incomplete. True if anything was deleted."""
    removed = False
    if run_dir.parent.is_dir():
        for pattern in (f".{run_dir.name}.partial-*", f".{run_dir.name}.old-*"):
            for left in run_dir.parent.glob(pattern):
                shutil.rmtree(left, ignore_errors=True)
                removed = True
    if run_dir.exists() and not is_complete(run_dir):
        shutil.rmtree(run_dir, ignore_errors=True) if run_dir.is_dir() else run_dir.unlink()
        removed = True
    return removed


# ---------------------------------------------------------------------------- execution


def _execute(config_dict: dict[str, Any], out_dir: str, jax_cache: str | None = None) -> dict[str, Any]:
    """Run one config into ``out_dir`` (in a worker or in-process); never raises an
    ``Exception``: failures come back with their traceback."""
    t0 = time.perf_counter()
    try:
        if jax_cache:
            import jax

            jax.config.update("jax_compilation_cache_dir", jax_cache)
        from .runs import run

        result = run(RunConfig.from_dict(config_dict), out_dir)
        return {"ok": True, "seconds": time.perf_counter() - t0, "test_loglik": result.final["test_loglik"],
                "host": socket.gethostname()}
    except Exception:
        return {"ok": False, "seconds": time.perf_counter() - t0, "error": traceback.format_exc(),
                "host": socket.gethostname()}


def _prepare_dataset(dataset: str, seed: int) -> str | None:
    """Generate (and cache) a built-in dataset once before its runs start, so concurrent
    runs of the same task and seed do not all generate it. Returns an error or None."""
    try:
        from .datasets import load_dataset

        load_dataset(dataset, seed=seed)
        return None
    except Exception as e:  # the runs will fail with the same error, with a traceback
        return f"{type(e).__name__}: {e}"


def _machine() -> dict[str, Any]:
    import importlib.metadata as md

    try:
        version = md.version("prefekf")
    except md.PackageNotFoundError:  # pragma: no cover
        version = None
    return {"hostname": socket.gethostname(), "platform": platform.platform(), "python": platform.python_version(),
            "processor": platform.processor() or platform.machine(), "cpu_count": os.cpu_count(), "prefekf": version}


class _Tracker:
    """Counts, failures, sweep.json / failures.json and the rich progress display."""

    def __init__(self, out: Path, spec: SweepSpec, planned: list[PlannedRun], backend: str, show_progress: bool,
                 on_result: Callable[[PlannedRun, dict], None] | None):
        self.out, self.spec, self.planned, self.backend = out, spec, planned, backend
        self.on_result = on_result
        self.counts = {"planned": len(planned), "done": 0, "skipped": 0, "failed": 0, "running": 0, "redone": 0}
        self.status: dict[str, str] = {}
        self.failures: list[dict[str, Any]] = []
        self.ray_address: str | None = None
        self.extra: dict[str, Any] = {}
        self.started = time.strftime("%Y-%m-%dT%H:%M:%S%z")
        self.history = _previous_invocations(out / "sweep.json")
        self.progress = None
        if show_progress:
            from rich.console import Console
            from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

            self.progress = Progress(TextColumn("[bold]sweep {task.description}"), BarColumn(), MofNCompleteColumn(),
                                     TextColumn("done {task.fields[done]} · running {task.fields[running]} · "
                                                "failed {task.fields[failed]} · skipped {task.fields[skipped]}"),
                                     TimeElapsedColumn(), console=Console(stderr=True))
            self.bar = self.progress.add_task(spec.name, total=len(planned), done=0, running=0, failed=0, skipped=0)

    def __enter__(self):
        if self.progress is not None:
            self.progress.start()
        return self

    def __exit__(self, *exc):
        if self.progress is not None:
            self.progress.stop()
        self.write_sweep_json(finished=exc[0] is None)

    def refresh(self) -> None:
        if self.progress is not None:
            c = self.counts
            self.progress.update(self.bar, completed=c["done"] + c["skipped"] + c["failed"], done=c["done"],
                                 running=c["running"], failed=c["failed"], skipped=c["skipped"])

    def skip(self, p: PlannedRun) -> None:
        self.counts["skipped"] += 1
        self.status[p.run_id] = "skipped"
        self.refresh()

    def record(self, p: PlannedRun, res: dict[str, Any]) -> None:
        if res.get("ok"):
            self.counts["done"] += 1
            self.status[p.run_id] = "done"
        else:
            self.counts["failed"] += 1
            self.status[p.run_id] = "failed"
            self.failures.append({"run_id": p.run_id, "settings": p.settings, "config": p.config.to_dict(),
                                  "error": res.get("error", "unknown error"), "host": res.get("host"),
                                  "seconds": res.get("seconds")})
            _write_json(self.out / "failures.json", self.failures)
        if self.on_result is not None:
            self.on_result(p, res)
        self.refresh()

    def write_sweep_json(self, *, finished: bool) -> None:
        c = {k: v for k, v in self.counts.items() if k != "running"}
        d = {
            "name": self.spec.name,
            "grid": spec_summary(self.spec),
            "spec": self.spec.to_dict(),
            "backend": self.backend,
            "ray_address": self.ray_address,
            "machine": _machine(),
            "started": self.started,
            "finished": time.strftime("%Y-%m-%dT%H:%M:%S%z") if finished else None,
            "status": "finished" if finished else "interrupted or running",
            "counts": c,
            **self.extra,
            "runs": [{"run_id": p.run_id, "settings": p.settings, "status": self.status.get(p.run_id, "pending")}
                     for p in self.planned],
            "history": self.history,
        }
        _write_json(self.out / "sweep.json", d)


def run_sweep(
    spec: SweepSpec,
    out: str | os.PathLike,
    *,
    backend: str = "ray",
    address: str | None = None,
    num_cpus: int | None = None,
    cpus_per_run: float = 1.0,
    max_retries: int = 1,
    worker_max_calls: int = 10,
    jax_cache: str | os.PathLike | None = None,
    show_progress: bool = True,
    on_result: Callable[[PlannedRun, dict], None] | None = None,
) -> SweepResult:
    """Run every incomplete run of ``spec`` into ``out`` (RESULTS_DIR) and return the counts.

    Args:
        backend: ``"ray"`` or ``"serial"`` (in this process, one run after another).
        address: Ray cluster address (``ray.init(address=...)``); None starts a local Ray
            instance with ``num_cpus`` CPUs (default: all), no dashboard, its temp files
            in a fresh ``/tmp/prefekf-ray-*`` folder removed afterwards.
        cpus_per_run: Ray CPUs reserved per run (the runs' concurrency = CPUs / this).
        max_retries: Ray retries of a run whose worker process died (crash, kill, out of
            memory) before it is recorded as failed; exceptions inside a run are not
            retried (they are deterministic) but recorded with their traceback.
        worker_max_calls: a Ray worker process is replaced after this many runs, which
            bounds memory growth from per-run JIT caches (0 = never).
        jax_cache: a folder for JAX's persistent compilation cache, shared by the runs
            (on a cluster: a path every node can write). Runs with the same shapes then
            compile once, which saves most of a small run's time — but later runs report
            smaller compile and total times, so leave it off for runtime comparisons.
        on_result: called with (run, result dict) after every executed run.
    """
    if backend not in ("ray", "serial"):
        raise ConfigError(f"backend={backend!r}: must be 'ray' or 'serial'")
    if cpus_per_run <= 0:
        raise ConfigError(f"cpus_per_run={cpus_per_run!r}: must be > 0")
    out = Path(out).expanduser().resolve()
    cache = str(Path(jax_cache).expanduser().resolve()) if jax_cache else None
    planned = plan(spec)
    out.mkdir(parents=True, exist_ok=True)
    (out / "failures.json").unlink(missing_ok=True)
    todo: list[PlannedRun] = []
    with _Tracker(out, spec, planned, backend, show_progress, on_result) as tr:
        for p in planned:
            d = out / RESULTS_SUBDIR / p.run_id
            if is_complete(d):
                _clean_leftovers_temp_only(d)
                tr.skip(p)
            else:
                if _clean_leftovers(d):
                    tr.counts["redone"] += 1
                todo.append(p)
        tr.write_sweep_json(finished=False)
        if todo:
            if backend == "serial":
                _run_serial(todo, out, tr, cache)
            else:
                _run_ray(todo, out, tr, address=address, num_cpus=num_cpus, cpus_per_run=cpus_per_run,
                         max_retries=max_retries, worker_max_calls=worker_max_calls, jax_cache=cache)
        tr.counts["running"] = 0
    counts = {k: v for k, v in tr.counts.items() if k != "running"}
    return SweepResult(out, planned, counts, tr.failures, tr.ray_address)


def _clean_leftovers_temp_only(run_dir: Path) -> None:
    for pattern in (f".{run_dir.name}.partial-*", f".{run_dir.name}.old-*"):
        for left in run_dir.parent.glob(pattern):
            shutil.rmtree(left, ignore_errors=True)


def _previous_invocations(path: Path) -> list[dict[str, Any]]:
    """The invocation history kept in an existing sweep.json, plus that file's own entry."""
    try:
        old = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return []
    keep = ("name", "grid", "started", "finished", "status", "counts", "backend", "ray_address")
    return (list(old.get("history") or []) + [{k: old.get(k) for k in keep}])[-50:]


def _run_serial(todo: list[PlannedRun], out: Path, tr: _Tracker, jax_cache: str | None) -> None:
    for p in todo:
        tr.counts["running"] = 1
        tr.refresh()
        res = _execute(p.config.to_dict(), str(out / RESULTS_SUBDIR / p.run_id), jax_cache)
        tr.counts["running"] = 0
        tr.record(p, res)


def _run_ray(todo: list[PlannedRun], out: Path, tr: _Tracker, *, address: str | None, num_cpus: int | None,
             cpus_per_run: float, max_retries: int, worker_max_calls: int, jax_cache: str | None) -> None:
    if address is None:
        # A private local instance: no token authentication (nothing else connects to it; a
        # token would be written to ~/.ray) and no usage statistics. Ray reads these on import.
        os.environ.setdefault("RAY_AUTH_MODE", "disabled")
        os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    import ray

    temp_dir = None
    pending: dict[Any, PlannedRun] = {}
    started_here = not ray.is_initialized()
    try:
        if started_here and address is None:
            # Short path: Ray's unix sockets live under it (length limit ~107 characters).
            temp_dir = tempfile.mkdtemp(prefix="prefekf-ray-", dir="/tmp" if os.path.isdir("/tmp") else None)
            ray.init(num_cpus=num_cpus or os.cpu_count(), include_dashboard=False, _temp_dir=temp_dir,
                     log_to_driver=False, configure_logging=False)
        elif started_here:
            env = {k: v for k, v in os.environ.items() if k.startswith("PREFEKF_")}
            try:
                ray.init(address=address, log_to_driver=False, configure_logging=False,
                         runtime_env={"env_vars": env} if env else None)
            except (ConnectionError, TimeoutError, RuntimeError, ValueError) as e:
                raise ConfigError(f"address={address!r}: cannot connect to a Ray cluster ({type(e).__name__}: {e})") from e
        ctx = ray.get_runtime_context()
        tr.ray_address = getattr(ctx, "gcs_address", None) or address or "local"
        cpus = float(ray.cluster_resources().get("CPU", 1.0))
        slots = max(1, int(cpus // cpus_per_run))
        tr.extra["ray"] = {"address": tr.ray_address, "cluster_cpus": cpus, "cpus_per_run": cpus_per_run,
                           "max_retries": max_retries, "nodes": len(ray.nodes())}
        tr.write_sweep_json(finished=False)
        prep = ray.remote(num_cpus=cpus_per_run, max_retries=max_retries)(_prepare_dataset)
        run_remote = ray.remote(num_cpus=cpus_per_run, max_retries=max_retries, retry_exceptions=False,
                                max_calls=worker_max_calls)(_execute_after)
        generated = _generated_builtin_names()
        prep_refs: dict[tuple[str, int], Any] = {}
        for p in todo:
            key = (p.config.dataset, p.config.dataset_seed)
            if p.config.dataset in generated and key not in prep_refs:
                prep_refs[key] = prep.remote(*key)
            dep = prep_refs.get(key)
            ref = run_remote.remote(dep, p.config.to_dict(), str(out / RESULTS_SUBDIR / p.run_id), jax_cache)
            pending[ref] = p
        while pending:
            tr.counts["running"] = min(len(pending), slots)
            tr.refresh()
            ready, _ = ray.wait(list(pending), num_returns=1, timeout=1.0)
            for ref in ready:
                p = pending.pop(ref)
                try:
                    res = ray.get(ref)
                except Exception as e:  # worker died more than max_retries times, or the task was cancelled
                    res = {"ok": False, "error": f"{type(e).__name__}: {e}"}
                tr.counts["running"] = min(len(pending), slots)
                tr.record(p, res)
    except BaseException:  # Ctrl-C or a driver error: stop the runs in flight
        for ref in pending:
            try:
                ray.cancel(ref, force=True)
            except Exception:
                pass
        raise
    finally:
        if started_here and ray.is_initialized():
            ray.shutdown()
        if temp_dir is not None:
            shutil.rmtree(temp_dir, ignore_errors=True)


def _execute_after(_dependency: Any, config_dict: dict[str, Any], out_dir: str, jax_cache: str | None) -> dict[str, Any]:
    """:func:`_execute` once ``_dependency`` (a dataset preparation, or None) is done."""
    return _execute(config_dict, out_dir, jax_cache)


def _generated_builtin_names() -> set[str]:
    from .datasets import list_builtin

    return {b["name"] for b in list_builtin() if b.get("kind") == "generated"}


# ---------------------------------------------------------------------------- helpers


def _as_int(x: Any, name: str) -> int:
    if isinstance(x, bool):
        raise ConfigError(f"{name}: {x!r} is not an integer")
    try:
        if isinstance(x, float) and not x.is_integer():
            raise ValueError
        return int(x)
    except (TypeError, ValueError):
        raise ConfigError(f"{name}: {x!r} is not an integer") from None


def _jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    return x


def _write_json(path: Path, obj: Any) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(_jsonable(obj), indent=2) + "\n")
    os.replace(tmp, path)


def spec_summary(spec: SweepSpec) -> str:
    """One line describing the grid (for the CLI and the report)."""
    parts = [f"{len(spec.tasks)} task(s)", f"{len(spec.seeds)} seed(s)", f"methods {', '.join(spec.methods)}",
             f"acquisitions {', '.join(spec.all_acquisitions)}"]
    parts += [f"{k} ∈ {{{', '.join(_fmt(v) for v in vals)}}}" for k, vals in spec.grid.items()]
    return " × ".join(parts)


def iter_run_dirs(results_dir: str | os.PathLike) -> Iterable[Path]:
    """Complete run directories under ``results_dir`` (any depth; hidden folders skipped)."""
    root = Path(results_dir)
    for cfg in sorted(root.rglob("config.json")):
        rel = cfg.parent.relative_to(root)
        if any(part.startswith(".") for part in rel.parts):
            continue
        if is_complete(cfg.parent):
            yield cfg.parent
