"""Sweep presets named after the paper's experiments (§5 and the appendix), the task
names a sweep accepts, and :func:`resolve_spec` (preset, then sweep file, then flags).

Small CPU scale (default): built-in tasks halfcheetah-mixed, hopper-mixed,
walker2d-mixed, seeds 0–2, budget 20, pool 3,000, test 1,000 pairs; the ``main`` preset
(and ``calibration``, its grid) adds the navigation tasks maze2d-umaze, maze2d-medium,
maze2d-large (the paper's three domains, §5: locomotion and navigation built in). Paper scale: 12 seeds
and the run defaults (budget 60, pool 150,000, test 3,000). The ``soar`` preset takes the
folder of SOAR task folders (``--soar-root`` or ``$PREFEKF_SOAR_ROOT``): SOAR is real
WidowX robot data (Zhou et al. 2024, "Autonomous improvement of instruction following
skills via foundation models"), processed into success/failure folders; it is not
shipped with prefekf. The ``pixels`` preset is the paper's pixel comparison on the built-in
pixel tasks (EKF, ensemble, dropout × InfoGain and random, B = 60; docs/pixels.md).
"""

from __future__ import annotations

import dataclasses

import os
import re
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

from ...learning.config import ConfigError
from ...posteriors import METHODS
from .spec import SweepSpec, load_spec_file, merge_spec

__all__ = ["MAIN_TASKS", "PRESETS", "OFFLINE_RL_PRESET", "offline_rl_preset", "preset", "resolve_spec", "canonical_task", "task_label", "find_soar_tasks", "ALL_METHODS", "BASELINES",
           "SAME_COMPUTE_UPDATE_STEPS"]

#: Every registered posterior method (PreferenceEKF first), and the baselines.
ALL_METHODS = tuple(METHODS)
BASELINES = tuple(m for m in METHODS if m != "ekf")
SMALL_TASKS = ("halfcheetah-mixed", "hopper-mixed", "walker2d-mixed")
#: The ``main`` preset's tasks: the locomotion tasks and the sparse-reward Maze2D tasks.
MAIN_TASKS = (*SMALL_TASKS, "maze2d-umaze", "maze2d-medium", "maze2d-large")
SMALL_SEEDS = (0, 1, 2)
PAPER_SEEDS = tuple(range(12))
#: Small CPU scale: every run a few minutes at most on 2 cores (paper scale: RunConfig defaults).
SMALL_BASE: dict[str, Any] = {"budget": 20, "pool_size": 3000, "test_size": 1000}
#: ``same-compute`` preset: gradient steps per label for the baselines (default 420), cut
#: to roughly the cost of one iterated-EKF update (paper appendix "Training runtime under
#: the same compute budget").
SAME_COMPUTE_UPDATE_STEPS = 20


def canonical_task(task: str) -> str:
    """Built-in names lower-cased with ``default`` resolved; paths made absolute.

    Raises DatasetError (naming the task) if it is neither a built-in name nor a path.
    """
    from ...data.datasets import DEFAULT_TASK, detect_kind

    kind = detect_kind(task)
    if kind == "builtin":
        key = task.strip().lower()
        return DEFAULT_TASK if key == "default" else key
    return str(Path(task).expanduser().resolve())


def task_label(dataset: str) -> str:
    """A short, file-name-safe label for a task: the built-in name, or the file stem /
    folder name of a dataset path (for SOAR, the task folder's name)."""
    from ...data.datasets import DEFAULT_TASK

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
    from ...data.datasets import is_soar_dir

    root = Path(root).expanduser()
    found: list[str] = []
    for depth in range(0, 4):
        for p in sorted(root.glob("/".join(["*"] * depth)) if depth else [root]):
            if p.is_dir() and is_soar_dir(p):
                found.append(str(p.resolve()))
    return sorted(dict.fromkeys(found))



def _preset_main(scale: dict) -> dict:
    return dict(tasks=MAIN_TASKS, methods=ALL_METHODS, acquisitions=("infogain",))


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
    return dict(tasks=MAIN_TASKS, methods=ALL_METHODS, acquisitions=("infogain",))


def _preset_soar(scale: dict) -> dict:
    root = scale["soar_root"] or os.environ.get("PREFEKF_SOAR_ROOT")
    if not root:
        raise ConfigError("preset 'soar': give the folder of SOAR task folders with --soar-root PATH (or $PREFEKF_SOAR_ROOT)")
    if not Path(root).expanduser().is_dir():
        raise ConfigError(f"preset 'soar': --soar-root {root}: no such directory")
    tasks = find_soar_tasks(root)
    if not tasks:
        raise ConfigError(f"preset 'soar': {root}: no SOAR task folders (with success/ and failure/) found")
    # SOAR pools are small (every success × failure pair); let the data cap pool and test.
    base = {} if scale["paper"] else {"budget": SMALL_BASE["budget"]}
    return dict(tasks=tuple(tasks), methods=ALL_METHODS, acquisitions=("infogain",), base=base, _replace_base=True)


def _preset_pixels(scale: dict) -> dict:
    # the paper's pixel comparison (appendix "Reward learning from pixel data"): EKF, ensemble and
    # dropout on frames, InfoGain and random; the run defaults (B = 60) at both scales, the image
    # defaults for the rest (docs/pixels.md)
    from ...data.datasets.mujoco_pixels import PIXEL_TASKS

    return dict(tasks=tuple(PIXEL_TASKS), methods=("ekf", "ensemble", "dropout"), acquisitions=("infogain",), base={},
                _replace_base=True)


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
    "pixels": _preset_pixels,
}


#: The ``offline-rl`` preset (the paper's downstream test): IQL on the reward of
#: every complete run of a reward-learning sweep (all its methods × InfoGain and random
#: querying), plus the ``gt`` and ``zero`` references per task and seed, each IQL run with
#: the seed of its reward run. It refers to the reward sweep by its RESULTS_DIR
#: (``prefekf sweep --preset offline-rl --reward-sweep DIR --out DIR2``; planning and
#: execution: :mod:`prefekf.offline_rl.sweep`).
OFFLINE_RL_PRESET = "offline-rl"
_OFFLINE_RL_SCALES = {
    False: {"steps": 100_000, "eval_every": 10_000, "eval_episodes": 5},    # small CPU scale
    True: {"steps": 1_000_000, "eval_every": 50_000, "eval_episodes": 5},   # the paper's 1M IQL steps
}


def offline_rl_preset(*, paper_scale: bool = False) -> dict[str, Any]:
    """IQL settings of the ``offline-rl`` preset: ``steps``, ``eval_every``,
    ``eval_episodes`` (small scale 100K steps, paper scale 1M), and the references
    ``("gt", "zero")``."""
    return {**_OFFLINE_RL_SCALES[bool(paper_scale)], "references": ("gt", "zero")}


def preset(name: str, *, paper_scale: bool = False, soar_root: str | os.PathLike | None = None) -> SweepSpec:
    """The sweep of one of the paper's experiments (see the module docstring).

    Small CPU scale (default): built-in tasks halfcheetah-mixed, hopper-mixed,
    walker2d-mixed (``main`` and ``calibration``: :data:`MAIN_TASKS`, with the Maze2D
    tasks), seeds 0–2, and :data:`SMALL_BASE` (budget 20, pool 3,000, test 1,000
    pairs). Paper scale: 12 seeds and the RunConfig defaults (budget 60, pool 150,000,
    test 3,000). Scaling presets use walker2d-mixed only and active querying only.
    """
    if name == OFFLINE_RL_PRESET:
        raise ConfigError(f"preset {name!r} runs offline RL on a reward-learning sweep's runs, not a grid of runs: "
                          "prefekf sweep --preset offline-rl --reward-sweep RESULTS_DIR --out DIR")
    if name not in PRESETS:
        raise ConfigError(f"preset={name!r}: unknown; presets: {', '.join([*PRESETS, OFFLINE_RL_PRESET])}")
    parts = PRESETS[name]({"paper": paper_scale, "soar_root": soar_root})
    replace_base = parts.pop("_replace_base", False)
    base = {} if paper_scale else dict(SMALL_BASE)
    base = dict(parts.pop("base", {})) if replace_base else {**base, **parts.pop("base", {})}
    parts.setdefault("tasks", SMALL_TASKS)
    return SweepSpec(seeds=PAPER_SEEDS if paper_scale else SMALL_SEEDS, base=base, name=name,
                     paper_scale=paper_scale, **parts)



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
        spec = merge_spec(spec, file_d)
    except ConfigError as e:
        raise ConfigError(f"{source}: {e}") if source else e
    flags: dict[str, Any] = {"tasks": tasks, "seeds": seeds, "methods": methods, "acquisitions": acquisitions,
                             "include_random": include_random, "base": dict(base or {}), "grid": dict(grid or {})}
    if method_options:
        flags["base"]["method_options"] = dict(method_options)
    merged = merge_spec(spec, flags)
    if methods:  # --methods narrows the grid: the overrides of the methods it leaves out go with them
        merged = dataclasses.replace(merged, method_overrides={m: o for m, o in merged.method_overrides.items()
                                                               if m in merged.methods})
    return merged
