"""Built-in Maze2D tasks (the paper's navigation domain, D4RL's ``maze2d-*``), generated
locally and cached like the generated MuJoCo tasks.

Tasks (:data:`MAZE_TASKS`): ``maze2d-umaze``, ``maze2d-medium``, ``maze2d-large`` (the
sparse goal reward) and ``maze2d-umaze-dense``, ``maze2d-medium-dense``,
``maze2d-large-dense`` (the dense one). A task and its ``-dense`` twin have the same
trajectories (same recipe and seed); they differ in ``rewards`` only (both rewards are
stored in every file). The recipe: :mod:`prefekf.data.datasets.maze_recipe`; observation
layout and rewards: :mod:`prefekf.data.datasets.maze_layout`. Files are cached under
:func:`cache_root` ``/ "datasets"`` as ``maze2d-umaze-seed0-n50000-r1.hdf5`` (plus a hash
of non-default options), with the SHA-256 of every array (the cache rules of
:mod:`prefekf.data.datasets.mujoco_generated`: a file is reused only when every checksum
matches and its metadata names this recipe, seed and size).
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path
from typing import Any

from .base import DatasetError, TrajectoryDataset
from .cache import cache_root
from .generated_file import Generation, ensure_file, load_file, options_suffix
from .maze_layout import MAX_EPISODE_STEPS
from .maze_recipe import RECIPE_VERSION, MazeRecipe, generate_maze_arrays, maze_recipe_identity

__all__ = ["MAZE_TASKS", "DEFAULT_NUM_STATES", "cached_path", "generate_maze", "load_maze"]

#: The default size: that of the generated MuJoCo tasks, so a pool costs the same (D4RL's
#: maze2d files hold 1–4M steps; BENCHMARKS.md, "Maze2D").
DEFAULT_NUM_STATES = 50_000
_NAMES = {"umaze": "U maze", "medium": "medium maze", "large": "large maze"}


def _task(maze: str, reward: str) -> MazeRecipe:
    what = "sparse reward (1 within 0.5 of the goal)" if reward == "sparse" else "dense reward exp(-distance to the goal)"
    desc = f"PointMaze {_NAMES[maze]}, waypoint planner with action noise to random goals; {what}"
    return MazeRecipe(maze, reward, desc, MAX_EPISODE_STEPS[maze])


MAZE_TASKS: dict[str, MazeRecipe] = {
    f"maze2d-{maze}{'' if reward == 'sparse' else '-dense'}": _task(maze, reward)
    for maze in MAX_EPISODE_STEPS for reward in ("sparse", "dense")
}

_OPTION_NAMES = ("max_episode_steps", "noise", "max_goal_steps")


def _recipe(name: str, options: dict[str, Any]) -> MazeRecipe:
    if name not in MAZE_TASKS:
        raise DatasetError(f"builtin:{name}: unknown Maze2D task (known: {', '.join(MAZE_TASKS)})")
    unknown = set(options) - set(_OPTION_NAMES)
    if unknown:
        raise TypeError(f"unknown generation option(s) {sorted(unknown)}; allowed: {list(_OPTION_NAMES)}")
    opts = {k: (float(v) if k == "noise" else int(v)) for k, v in options.items() if v is not None}
    for k, v in opts.items():
        if v < (0 if k == "noise" else 1):
            raise ValueError(f"generation option {k} must be >= {0 if k == 'noise' else 1}, got {v}")
    return dataclasses.replace(MAZE_TASKS[name], **opts)


def cached_path(name: str, *, seed: int = 0, num_states: int = DEFAULT_NUM_STATES,
                cache_dir: str | os.PathLike[str] | None = None, **options: Any) -> Path:
    """Where the generated file for these settings lives (it may not exist yet)."""
    suffix = options_suffix(_recipe(name, options), MAZE_TASKS[name], _OPTION_NAMES)
    return cache_root(cache_dir) / "datasets" / f"{name}-seed{int(seed)}-n{int(num_states)}-r{RECIPE_VERSION}{suffix}.hdf5"


def generate_maze(name: str, *, seed: int = 0, num_states: int = DEFAULT_NUM_STATES,
                  cache_dir: str | os.PathLike[str] | None = None, force: bool = False, **options: Any) -> Path:
    """Generate (or reuse) the cached D4RL-schema file of a Maze2D task; its path.

    Args:
        name: a key of :data:`MAZE_TASKS`; seed: generation seed; num_states: steps stored;
        cache_dir: cache root; force: regenerate even if a valid file exists;
        **options: ``max_episode_steps``, ``noise``, ``max_goal_steps`` (they change the
        file name).

    Raises:
        DatasetError: the cache cannot hold the file (one line naming the path), or
            gymnasium-robotics is missing.
    """
    return _ensure_cached(name, seed=seed, num_states=num_states, cache_dir=cache_dir, force=force, **options)[0]


def _ensure_cached(name: str, *, seed: int, num_states: int, cache_dir: Any, force: bool, **options: Any
                   ) -> tuple[Path, TrajectoryDataset | None]:
    if int(num_states) < 1:
        raise ValueError(f"num_states must be >= 1, got {num_states}")
    recipe = _recipe(name, options)
    path = cached_path(name, seed=seed, num_states=num_states, cache_dir=cache_dir, **options)
    gen = Generation(name, int(seed), int(num_states), maze_recipe_identity(name, seed, num_states, recipe),
                     generate=lambda: generate_maze_arrays(name, int(seed), int(num_states), recipe),
                     extra_fields=lambda arrays: arrays["extra"],
                     summary=lambda md: f"{md['num_trajectories']} episodes, {md['goals_reached']} goals")
    return ensure_file(path, gen, force=force)


def load_maze(name: str, *, seed: int = 0, num_states: int = DEFAULT_NUM_STATES,
              cache_dir: str | os.PathLike[str] | None = None, force: bool = False, **options: Any) -> TrajectoryDataset:
    """Generate (once, cached) and load a Maze2D task: a :class:`TrajectoryDataset` with
    ``kind="generated"``, ``source="builtin:NAME"``, observations float32 ``[num_states, 6]``
    (:data:`~prefekf.data.datasets.maze_layout.OBS_NAMES`), the task's rewards, and the
    maze (``maze_map``, ``eval_goal_cell``, ``env_id``, …) and ``cache_path`` in ``metadata``."""
    kw = dict(seed=seed, num_states=num_states, cache_dir=cache_dir, **options)
    return load_file(name, lambda again: _ensure_cached(name, force=again, **kw), force=force)
