"""Reference returns ``R_random`` and ``R_best`` for normalised scores.

Lookup order for a D4RL-schema file:

1. the file's attributes :data:`REF_MIN_ATTR` / :data:`REF_MAX_ATTR` (``ref_min_score``
   / ``ref_max_score``, D4RL's names), when both are present;
2. a built-in generated task (its metadata names a task of
   :data:`prefekf.data.datasets.mujoco_generated.GENERATED_TASKS` and stores ``best_params``):
   the generator's own controllers — uniform random actions in [−1, 1] for
   ``R_random``, the noise-free ``pi_best`` gait controller for ``R_best`` — each
   averaged over ``E`` seeded episodes of the recipe's length, computed once and cached
   in a side JSON file next to the dataset (:func:`sidecar_path`; the HDF5 file is never
   modified, so its arrays stay those of the recipe version);
3. a built-in Maze2D task (its metadata names the ``maze2d-waypoint-planner`` recipe): D4RL's
   maze2d normalisation with references computed by the same generator — uniform random
   actions for ``R_random``, the noise-free waypoint planner to the fixed evaluation goal
   for ``R_best`` (:func:`prefekf.data.datasets.maze_env.reference_returns`), 100
   episodes each in the evaluation environment, cached in the side file the same way;
4. otherwise None (a user's D4RL / Minari file without references).

The side file records the settings it was computed with (env id, episode count, seed,
episode length, ``best_params``); a side file with other settings is recomputed.
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from ..data.datasets.mujoco_generated import GENERATED_TASKS
from ..data.datasets.mujoco_recipe import GaitController, make_env, mujoco_warnings_to_log, run_episode
from .rollouts import episode_seeds
from .transitions import read_file_attrs

__all__ = [
    "ENV_ID_ATTR",
    "REF_MAX_ATTR",
    "REF_MIN_ATTR",
    "ReferenceScores",
    "compute_reference_returns",
    "env_id_of",
    "reference_scores",
    "sidecar_path",
]

REF_MIN_ATTR = "ref_min_score"
REF_MAX_ATTR = "ref_max_score"
ENV_ID_ATTR = "env_id"
_SIDECAR_SUFFIX = ".refscores.json"
_SIDECAR_VERSION = 1


class ReferenceScores(NamedTuple):
    """``r_random`` / ``r_best`` (undiscounted episode returns) and where they came from
    (``"attrs"`` or the side file's path)."""

    r_random: float
    r_best: float
    source: str


def sidecar_path(path: str | os.PathLike[str]) -> Path:
    """The side JSON of a dataset file: ``name.hdf5`` → ``name.refscores.json``."""
    p = Path(path)
    return p.with_name(p.stem + _SIDECAR_SUFFIX)


def env_id_of(path: str | os.PathLike[str]) -> str | None:
    """The gymnasium id a D4RL-schema file names in its :data:`ENV_ID_ATTR` attribute."""
    v = read_file_attrs(path).get(ENV_ID_ATTR)
    return str(v) if v else None


def compute_reference_returns(
    env_id: str,
    best_params: np.ndarray,
    *,
    num_episodes: int = 10,
    seed: int = 0,
    max_episode_steps: int = 1000,
) -> dict[str, list[float]]:
    """Returns of the generator's random and best controllers, ``E`` episodes each.

    Episode ``i`` of both controllers resets with :func:`episode_seeds` ``(seed, E)[i]``;
    the random actions come from ``np.random.default_rng(seed)``.

    Returns:
        ``{"random_returns": [E floats], "best_returns": [E floats]}``.
    """
    with mujoco_warnings_to_log():
        env = make_env(env_id, int(max_episode_steps))
    try:
        nj = env.action_space.shape[0]
        theta = np.asarray(best_params, dtype=np.float64)
        if theta.shape != (5 * nj + 4,):
            raise ValueError(f"best_params has {theta.size} entries, {env_id} needs {5 * nj + 4}")
        pi_best = GaitController(theta, nj, float(env.unwrapped.dt))
        rng = np.random.default_rng(int(seed))
        seeds = episode_seeds(seed, num_episodes)
        with mujoco_warnings_to_log():
            rand = [run_episode(env, None, 1.0, int(s), rng, int(max_episode_steps), record=False)[0] for s in seeds]
            best = [run_episode(env, pi_best, 0.0, int(s), None, int(max_episode_steps), record=False)[0] for s in seeds]
    finally:
        env.close()
    return {"random_returns": [float(x) for x in rand], "best_returns": [float(x) for x in best]}


def _settings(md: dict[str, Any], num_episodes: int, seed: int) -> dict[str, Any] | None:
    """The settings that define the references of a generated file, or None."""
    if md.get("name") not in GENERATED_TASKS or "best_params" not in md or not md.get("env_id"):
        return None
    return {
        "version": _SIDECAR_VERSION,
        "env_id": str(md["env_id"]),
        "max_episode_steps": int(md.get("max_episode_steps", GENERATED_TASKS[md["name"]].max_episode_steps)),
        "num_episodes": int(num_episodes),
        "seed": int(seed),
        "best_params": [float(x) for x in md["best_params"]],
    }


def _maze_settings(md: dict[str, Any], num_episodes: int, seed: int) -> dict[str, Any] | None:
    """The settings that define the references of a Maze2D file, or None."""
    if md.get("recipe") != "maze2d-waypoint-planner" or not md.get("maze") or not md.get("env_id"):
        return None
    return {"version": _SIDECAR_VERSION, "kind": "maze2d", "env_id": str(md["env_id"]), "maze": str(md["maze"]),
            "reward": str(md.get("reward", "sparse")), "max_episode_steps": int(md.get("max_episode_steps", 1000)),
            "maze_recipe_version": md.get("recipe_version"), "num_episodes": int(num_episodes), "seed": int(seed)}


def _compute(settings: dict[str, Any], num_episodes: int, seed: int) -> dict[str, list[float]]:
    """The reference returns these settings name (locomotion controllers or a maze's)."""
    if settings.get("kind") == "maze2d":
        from ..data.datasets.maze_env import reference_returns

        return reference_returns(settings["maze"], settings["reward"], episode_seeds(seed, num_episodes), seed=seed,
                                 max_episode_steps=settings["max_episode_steps"])
    return compute_reference_returns(settings["env_id"], np.asarray(settings["best_params"]), num_episodes=num_episodes,
                                     seed=seed, max_episode_steps=settings["max_episode_steps"])


_MAZE_EPISODES = 100
_NOTES = {"maze2d": "R_random: uniform random actions; R_best: the generator's noise-free waypoint planner to the fixed "
                    "goal (prefekf.offline_rl.reference_scores)"}


def _read_sidecar(path: Path, settings: dict[str, Any]) -> dict[str, Any] | None:
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(data, dict) or any(data.get(k) != v for k, v in settings.items()):
        return None
    if not all(isinstance(data.get(k), (int, float)) for k in (REF_MIN_ATTR, REF_MAX_ATTR)):
        return None
    return data


def _write_json_atomic(path: Path, data: dict[str, Any]) -> None:
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as f:
            json.dump(data, f, indent=1, sort_keys=True)
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        _unlink_quietly(tmp)
        raise


def _unlink_quietly(tmp: str) -> None:
    try:
        os.unlink(tmp)
    except OSError:
        pass


def reference_scores(
    path: str | os.PathLike[str],
    *,
    num_episodes: int | None = None,
    seed: int = 0,
    compute: bool = True,
) -> ReferenceScores | None:
    """``R_random`` and ``R_best`` of a D4RL-schema file (module docstring), or None.

    Args:
        path: the dataset file.
        num_episodes: episodes per controller for a generated task (default 10; 100 for a
            Maze2D task, whose random-action returns are mostly 0 with the odd start near
            the goal, so 10 episodes would leave the zero point noisy).
        seed: seed of those episodes.
        compute: compute and cache missing references of a generated task; with False,
            only existing attributes or a matching side file are used.
    """
    p = Path(path)
    attrs = read_file_attrs(p)
    lo, hi = attrs.get(REF_MIN_ATTR), attrs.get(REF_MAX_ATTR)
    if isinstance(lo, (int, float)) and isinstance(hi, (int, float)):
        return ReferenceScores(float(lo), float(hi), "attrs")
    settings = _settings(attrs, num_episodes or 10, seed) or _maze_settings(attrs, num_episodes or _MAZE_EPISODES, seed)
    if settings is None:
        return None
    side = sidecar_path(p)
    data = _read_sidecar(side, settings)
    if data is None:
        if not compute:
            return None
        rets = _compute(settings, settings["num_episodes"], seed)
        data = {
            **settings,
            **rets,
            REF_MIN_ATTR: float(np.mean(rets["random_returns"])),
            REF_MAX_ATTR: float(np.mean(rets["best_returns"])),
            "dataset": p.name,
            "note": _NOTES.get(settings.get("kind"), "R_random: uniform random actions; R_best: the generator's pi_best "
                                                     "(prefekf.offline_rl.reference_scores)"),
        }
        _write_json_atomic(side, data)
    return ReferenceScores(float(data[REF_MIN_ATTR]), float(data[REF_MAX_ATTR]), str(side))
