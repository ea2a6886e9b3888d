"""The reward model's input features: a fixed function of the observation, computed before
the z-score normalisation (``task.features``).

- ``observation``: the observation itself (every task but the mazes).
- ``goal-relative`` (Maze2D, observation layout
  :data:`prefekf.data.datasets.maze_layout.OBS_NAMES`): the observation followed by the
  goal relative to the position and its length — 9 features::

      [x, y, vx, vy, goal_x, goal_y, goal_x − x, goal_y − y, ‖goal − position‖]

  A goal-reaching reward depends on the position only through ``goal − position``; an MLP
  on ``(position, goal)`` has to learn that difference and its norm from a few dozen
  segment comparisons, and does not (the many-label fits in BENCHMARKS.md, "Maze2D"). The
  extra columns are computed from the observation, so the learned reward stays a function
  of the observation (EPIC against the true reward, offline-RL relabelling and the
  annotation app take raw observations as before).
- ``auto`` (default): ``goal-relative`` for a Maze2D dataset, ``observation`` otherwise.
"""

from __future__ import annotations

import numpy as np

from .datasets.base import DatasetError, TrajectoryDataset

__all__ = ["FEATURES", "MAZE_OBS_DIM", "FeatureError", "feature_dim", "feature_names", "input_features", "observation_dim",
           "resolve_features"]

#: The names ``task.features`` accepts (module docstring).
FEATURES = ("auto", "observation", "goal-relative")
#: The Maze2D observation size the goal-relative features take.
MAZE_OBS_DIM = 6


class FeatureError(DatasetError):
    """A feature map that does not fit the observations (a dataset error: the CLI reports it
    in one line)."""


def _is_maze(ds: TrajectoryDataset) -> bool:
    from .datasets.maze_layout import layout_of_metadata

    return ds.obs_dim == MAZE_OBS_DIM and layout_of_metadata(ds.metadata) is not None


def resolve_features(name: str, ds: TrajectoryDataset) -> str:
    """The concrete feature map (``observation`` or ``goal-relative``) ``name`` stands for
    on ``ds``; FeatureError naming the dataset and ``task.features`` when it does not fit."""
    if name not in FEATURES:
        raise FeatureError(f"task.features={name!r}: must be one of {', '.join(FEATURES)}")
    if name == "auto":
        return "goal-relative" if _is_maze(ds) else "observation"
    if name == "goal-relative" and not _is_maze(ds):
        raise FeatureError(f"{ds.source or ds.name}: task.features='goal-relative' needs a Maze2D dataset (observations "
                           f"[x, y, vx, vy, goal_x, goal_y] and the maze in its metadata); this one has {ds.obs_dim}-d "
                           "observations — use task.features=observation")
    return name


def feature_dim(name: str, obs_dim: int) -> int:
    """How many features ``name`` makes of ``obs_dim``-d observations."""
    return obs_dim + 3 if name == "goal-relative" else obs_dim


def observation_dim(name: str, input_dim: int) -> int:
    """The raw observation size whose ``name`` features have ``input_dim`` columns (the
    inverse of :func:`feature_dim`: what a learned reward takes, given its model's inputs)."""
    return input_dim - feature_dim(name, 0)


def feature_names(name: str, obs_names: list[str]) -> list[str]:
    """Column names of the features, given the observation's."""
    return [*obs_names, "goal_dx", "goal_dy", "goal_distance"] if name == "goal-relative" else list(obs_names)


def input_features(name: str, obs: np.ndarray) -> np.ndarray:
    """``[n, feature_dim]`` of raw observations ``[n, D]`` (module docstring; float32 for
    ``goal-relative``).

    The differences and the norm are taken in float64 from the float32 observation and
    rounded once (``sqrt`` is correctly rounded on every CPU, so the features are the same
    bits everywhere)."""
    if name == "observation":
        return np.asarray(obs)  # as given (the normalisation's arithmetic is unchanged)
    obs = np.asarray(obs, np.float32)
    if name != "goal-relative":
        raise FeatureError(f"unknown input features {name!r} (known: observation, goal-relative)")
    if obs.ndim != 2 or obs.shape[1] != MAZE_OBS_DIM:
        raise FeatureError(f"goal-relative features take Maze2D observations [n, {MAZE_OBS_DIM}], got shape {obs.shape}")
    o = obs.astype(np.float64)
    dx, dy = o[:, 4] - o[:, 0], o[:, 5] - o[:, 1]
    extra = np.stack([dx, dy, np.sqrt(dx * dx + dy * dy)], axis=1)
    return np.concatenate([obs, extra.astype(np.float32)], axis=1)
