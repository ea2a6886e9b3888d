"""The geometry and rewards of the Maze2D tasks: maze grids, cell coordinates, shortest
paths over cells, and D4RL's goal-reaching rewards as functions of the observation.

**Mazes.** The U, medium and large layouts are gymnasium-robotics' PointMaze maps
(``gymnasium_robotics.envs.maze.maps``: ``U_MAZE``, ``MEDIUM_MAZE``, ``LARGE_MAZE``; the
layouts of D4RL's ``maze2d-*`` tasks, Fu et al. 2020), read from the package when a task is
generated and stored in the dataset file's metadata (``maze_map``), so everything after
generation (plots, rewards, the planner) needs only that grid. A grid is ``rows × cols``
cells, ``1`` a wall; with cell size ``s`` (``maze_size_scaling``, 1 for PointMaze) the
centre of cell ``(i, j)`` is (gymnasium-robotics' ``cell_rowcol_to_xy``)::

    x = (j + 0.5) s − cols s / 2,     y = rows s / 2 − (i + 0.5) s

**Observation** (6-d, :data:`OBS_NAMES`): ``[x, y, vx, vy, goal_x, goal_y]`` — D4RL's
maze2d observation (position and velocity of the point mass, ``qpos`` and ``qvel``) with
the goal in effect at that step appended, so the reward is a function of the observation.

**Rewards** (D4RL's ``maze2d`` rewards; gymnasium-robotics' PointMaze uses a 0.45 radius
instead, these use D4RL's 0.5), with ``d = ‖(x, y) − (goal_x, goal_y)‖``::

    sparse:  r = 1  if d ≤ 0.5  else 0
    dense:   r = exp(−d)

A dataset row's reward is that of its own observation (the state before the step, as
D4RL's relabelled maze2d files). ``exp`` is the C library's scalar function
(:func:`math.exp`): NumPy's float64 ``exp`` picks a SIMD kernel at run time whose last bit
differs between CPUs (the same reason as
:class:`prefekf.data.datasets.mujoco_recipe.GaitController`); ``sqrt`` is correctly
rounded in every kernel.
"""

from __future__ import annotations

import math
from collections import deque
from typing import NamedTuple, Sequence

import numpy as np

__all__ = ["EVAL_GOAL_CELLS", "GOAL_RADIUS", "MAX_EPISODE_STEPS", "MAZES", "MazeLayout", "OBS_NAMES", "REWARD_KINDS", "goal_distance",
           "goal_rewards", "layout_of_metadata"]

#: The observation's columns (module docstring).
OBS_NAMES = ("x", "y", "vx", "vy", "goal_x", "goal_y")
#: D4RL's goal radius of the sparse reward.
GOAL_RADIUS = 0.5
REWARD_KINDS = ("sparse", "dense")
#: Maze name → the gymnasium-robotics map it is (``gymnasium_robotics.envs.maze.maps``).
MAZES = {"umaze": "U_MAZE", "medium": "MEDIUM_MAZE", "large": "LARGE_MAZE"}
#: D4RL's fixed evaluation target of each maze: the ``G`` cell of its maze string, as
#: ``(row, col)`` of the same grid (D4RL ``pointmaze/maze_model.py``: ``U_MAZE``,
#: ``MEDIUM_MAZE``, ``LARGE_MAZE``).
EVAL_GOAL_CELLS = {"umaze": (1, 1), "medium": (6, 6), "large": (7, 9)}
#: D4RL's episode lengths of ``maze2d-umaze`` / ``-medium`` / ``-large``.
MAX_EPISODE_STEPS = {"umaze": 300, "medium": 600, "large": 800}
_NEIGHBOURS = ((-1, 0), (0, 1), (1, 0), (0, -1))  # fixed order: shortest paths are deterministic


class MazeLayout(NamedTuple):
    """A maze grid: ``walls`` bool ``[rows, cols]`` (True = wall) and the cell size."""

    walls: np.ndarray
    scaling: float = 1.0

    @classmethod
    def from_map(cls, maze_map: Sequence[Sequence[object]], scaling: float = 1.0) -> "MazeLayout":
        """From a gymnasium-robotics map (``1`` wall; ``0`` or a goal/reset letter free)."""
        walls = np.array([[cell == 1 for cell in row] for row in maze_map], dtype=bool)
        if walls.ndim != 2 or walls.size == 0 or walls.all():
            raise ValueError(f"maze map must be a non-empty rectangular grid with a free cell, got shape {walls.shape}")
        return cls(walls, float(scaling))

    @property
    def rows(self) -> int:
        return int(self.walls.shape[0])

    @property
    def cols(self) -> int:
        return int(self.walls.shape[1])

    def to_map(self) -> list[list[int]]:
        """The grid as a JSON-ready list of rows of 0/1."""
        return self.walls.astype(int).tolist()

    def cell_center(self, cell: tuple[int, int]) -> np.ndarray:
        """float64 ``[2]``: the ``(x, y)`` centre of cell ``(i, j)`` (module docstring)."""
        i, j = cell
        s = self.scaling
        return np.array([(j + 0.5) * s - self.cols * s / 2.0, self.rows * s / 2.0 - (i + 0.5) * s])

    def cell_of(self, xy: Sequence[float]) -> tuple[int, int]:
        """The cell ``(i, j)`` holding position ``(x, y)`` (clamped to the grid)."""
        s = self.scaling
        i = math.floor((self.rows * s / 2.0 - float(xy[1])) / s)
        j = math.floor((float(xy[0]) + self.cols * s / 2.0) / s)
        return min(max(i, 0), self.rows - 1), min(max(j, 0), self.cols - 1)

    def free_cells(self) -> list[tuple[int, int]]:
        """Every free cell, row by row."""
        return [(int(i), int(j)) for i, j in zip(*np.nonzero(~self.walls))]

    def distances_to(self, goal: tuple[int, int]) -> np.ndarray:
        """int64 ``[rows, cols]``: moves (4-connected, through free cells) from each cell to
        ``goal`` by breadth-first search; −1 for walls and cells that cannot reach it."""
        dist = np.full(self.walls.shape, -1, dtype=np.int64)
        if self.walls[goal]:
            raise ValueError(f"goal cell {goal} is a wall")
        dist[goal] = 0
        queue = deque([goal])
        while queue:
            i, j = queue.popleft()
            for di, dj in _NEIGHBOURS:
                n = (i + di, j + dj)
                if 0 <= n[0] < self.rows and 0 <= n[1] < self.cols and not self.walls[n] and dist[n] < 0:
                    dist[n] = dist[i, j] + 1
                    queue.append(n)
        return dist

    def shortest_path(self, start: tuple[int, int], goal: tuple[int, int]) -> list[tuple[int, int]]:
        """Cells from ``start`` to ``goal`` (both included) along a shortest path; from a
        cell with several next cells, the first in the order up, right, down, left.

        Raises:
            ValueError: ``start`` is a wall or cannot reach ``goal``.
        """
        dist = self.distances_to(goal)
        if dist[start] < 0:
            raise ValueError(f"cell {start} cannot reach goal cell {goal}")
        path = [start]
        while path[-1] != goal:
            i, j = path[-1]
            path.append(next((i + di, j + dj) for di, dj in _NEIGHBOURS
                             if 0 <= i + di < self.rows and 0 <= j + dj < self.cols and dist[i + di, j + dj] == dist[i, j] - 1))
        return path


def layout_of_metadata(md: dict) -> MazeLayout | None:
    """The maze of a Maze2D dataset's metadata (``maze_map``, ``maze_size_scaling``), or
    None for any other dataset."""
    maze_map = md.get("maze_map")
    if not isinstance(maze_map, list) or not maze_map:
        return None
    try:
        return MazeLayout.from_map(maze_map, float(md.get("maze_size_scaling", 1.0)))
    except (TypeError, ValueError):
        return None


def goal_distance(obs: np.ndarray) -> np.ndarray:
    """float64 ``[n]``: distance from the position to the goal of each observation row
    ``[n, 6]`` (:data:`OBS_NAMES`)."""
    o = np.asarray(obs, dtype=np.float64)
    dx, dy = o[:, 0] - o[:, 4], o[:, 1] - o[:, 5]
    return np.sqrt(dx * dx + dy * dy)


def goal_rewards(obs: np.ndarray, kind: str) -> np.ndarray:
    """float64 ``[n]``: the ``sparse`` or ``dense`` reward of each observation row
    (module docstring)."""
    if kind not in REWARD_KINDS:
        raise ValueError(f"maze reward must be one of {REWARD_KINDS}, got {kind!r}")
    d = goal_distance(obs)
    if kind == "sparse":
        return (d <= GOAL_RADIUS).astype(np.float64)
    return np.array([math.exp(-x) for x in d.tolist()], dtype=np.float64)
