"""Built-in MuJoCo datasets generated locally with gymnasium (no download), cached.

Tasks (see :data:`GENERATED_TASKS`): ``halfcheetah-mixed`` (HalfCheetah-v5),
``hopper-mixed`` (Hopper-v5), ``walker2d-mixed`` (Walker2d-v5). Like D4RL's
"medium-replay" / "medium-expert" they mix poor to good behaviour; ``halfcheetah-replay``
(HalfCheetah-v5) is a "medium-replay"-style mix — the CEM search's candidates with small
noise and only 10 % of the best controller — on which behaviour cloning is poor, so
offline RL with the true reward separates clearly from zero-reward IQL; the recipe (version
:data:`RECIPE_VERSION`) is documented in :mod:`prefekf.data.datasets.mujoco_recipe`. Files are
cached under :func:`cache_root` ``/ "datasets"`` in the D4RL schema, with names like
``hopper-mixed-seed0-n50000-r2.hdf5`` (plus a hash of non-default options) and reused.

**Cache integrity.** Every file carries a SHA-256 checksum of each of its datasets and
of its metadata, written with it (attribute ``prefekf_checksums``, see
:mod:`prefekf.data.datasets.d4rl_hdf5`). A cached file is reused only when it reads, every
checksum matches and its metadata names this recipe, seed and size; otherwise it is
regenerated with a logged warning naming the cause (e.g. a flipped byte in the
uncompressed ``terminals``). A cached file without checksums (written before they were
introduced, with the same recipe version) is treated as stale and regenerated once:
verifying it would cost a full regeneration anyway. The cache folder is checked for
writability before a generation starts, and a folder standing where the file should be
is reported, never removed.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path
from typing import Any

import numpy as np

from .base import DatasetError, TrajectoryDataset
from .cache import cache_root
from .generated_file import Generation, ensure_file, load_file, options_suffix
from .mujoco_recipe import RECIPE_VERSION, GenRecipe, generate_arrays, recipe_identity

__all__ = [
    "GENERATED_TASKS",
    "RECIPE_VERSION",
    "DEFAULT_NUM_STATES",
    "GenRecipe",
    "cache_root",
    "cached_path",
    "generate_mujoco",
    "load_generated",
]

DEFAULT_NUM_STATES = 50_000

GENERATED_TASKS: dict[str, GenRecipe] = {
    "halfcheetah-mixed": GenRecipe(
        "HalfCheetah-v5", "HalfCheetah-v5, random to CEM-tuned sinusoidal-gait controller", search_horizon=300
    ),
    "hopper-mixed": GenRecipe("Hopper-v5", "Hopper-v5, random to CEM-tuned PD gait controller"),
    "walker2d-mixed": GenRecipe(
        "Walker2d-v5", "Walker2d-v5, random to CEM-tuned PD gait controller", search_iters=14
    ),
    "halfcheetah-replay": GenRecipe(
        "HalfCheetah-v5", "HalfCheetah-v5, replay of the CEM search's candidates, 10 % best controller", search_horizon=300,
        mix="replay",
    ),
}

_OPTION_NAMES = ("search_iters", "search_pop", "search_horizon", "max_episode_steps")


def _recipe(name: str, options: dict[str, Any]) -> GenRecipe:
    if name not in GENERATED_TASKS:
        raise DatasetError(f"builtin:{name}: unknown generated task (known: {', '.join(GENERATED_TASKS)})")
    unknown = set(options) - set(_OPTION_NAMES)
    if unknown:
        raise TypeError(f"unknown generation option(s) {sorted(unknown)}; allowed: {list(_OPTION_NAMES)}")
    opts = {k: int(v) for k, v in options.items() if v is not None}
    for k, v in opts.items():
        if v < 1:
            raise ValueError(f"generation option {k} must be >= 1, got {v}")
    return dataclasses.replace(GENERATED_TASKS[name], **opts)


def cached_path(
    name: str,
    *,
    seed: int = 0,
    num_states: int = DEFAULT_NUM_STATES,
    cache_dir: str | os.PathLike[str] | None = None,
    **options: Any,
) -> Path:
    """Where the generated file for these settings lives (it may not exist yet)."""
    suffix = options_suffix(_recipe(name, options), GENERATED_TASKS[name], _OPTION_NAMES)
    fname = f"{name}-seed{int(seed)}-n{int(num_states)}-r{RECIPE_VERSION}{suffix}.hdf5"
    return cache_root(cache_dir) / "datasets" / fname


def _generate_arrays(name: str, seed: int, num_states: int, recipe: GenRecipe) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Run the recipe (:func:`prefekf.data.datasets.mujoco_recipe.generate_arrays`)."""
    return generate_arrays(name, seed, num_states, recipe)


def generate_mujoco(
    name: str,
    *,
    seed: int = 0,
    num_states: int = DEFAULT_NUM_STATES,
    cache_dir: str | os.PathLike[str] | None = None,
    force: bool = False,
    **options: Any,
) -> Path:
    """Generate (or reuse) the cached D4RL-schema file of a built-in MuJoCo task.

    Args:
        name: a key of :data:`GENERATED_TASKS`.
        seed: generation seed.
        num_states: exact number of steps stored.
        cache_dir: cache root (default :func:`cache_root`).
        force: regenerate even if a valid cached file exists.
        **options: overrides of ``search_iters``, ``search_pop``, ``search_horizon``,
            ``max_episode_steps`` (they change the cache file name).

    Returns:
        Path of the cached HDF5 file.

    Raises:
        DatasetError: the cache cannot hold the file (folder not writable, a folder at
            the file's path, an OS error while writing); one line naming the path.
    """
    return _ensure_cached(name, seed=seed, num_states=num_states, cache_dir=cache_dir, force=force, **options)[0]


def _ensure_cached(
    name: str, *, seed: int, num_states: int, cache_dir: Any, force: bool, **options: Any
) -> tuple[Path, TrajectoryDataset | None]:
    """The cache file's path, and the verified dataset when an existing file was reused."""
    if int(num_states) < 1:
        raise ValueError(f"num_states must be >= 1, got {num_states}")
    recipe = _recipe(name, options)
    path = cached_path(name, seed=seed, num_states=num_states, cache_dir=cache_dir, **options)
    gen = Generation(
        name, int(seed), int(num_states), recipe_identity(name, seed, num_states, recipe),
        generate=lambda: _generate_arrays(name, int(seed), int(num_states), recipe),
        extra_fields=lambda arrays: {"infos/epsilon": arrays["epsilon"], "infos/policy": arrays["policy"]},
        summary=lambda md: f"{md['num_trajectories']} trajectories",
    )
    return ensure_file(path, gen, force=force)


def load_generated(
    name: str,
    *,
    seed: int = 0,
    num_states: int = DEFAULT_NUM_STATES,
    cache_dir: str | os.PathLike[str] | None = None,
    force: bool = False,
    **options: Any,
) -> TrajectoryDataset:
    """Generate (once, cached) and load a built-in MuJoCo task.

    Returns:
        A :class:`TrajectoryDataset` with ``kind="generated"``, ``source="builtin:NAME"``,
        observations float32 ``[num_states, obs_dim]``, env rewards ``[num_states]``;
        ``metadata`` has the env id, the recipe settings, the composition, the return
        quantiles (``return_quantiles``) and ``cache_path``.

    Raises:
        DatasetError: see :func:`generate_mujoco`.
    """
    kw = dict(seed=seed, num_states=num_states, cache_dir=cache_dir, **options)
    return load_file(name, lambda again: _ensure_cached(name, force=again, **kw), force=force)
