"""The point mass of gymnasium-robotics' PointMaze behind a flat observation: what the
Maze2D generator steps and the environment offline RL evaluates policies in.

:class:`PointMass` is PointMaze's own MuJoCo model and step
(``gymnasium_robotics.envs.maze.point_maze.PointMazeEnv``: the maze's walls built into
``point.xml``, ``timestep`` 0.01, one MuJoCo step per action, velocities clipped to ±5,
actions to [−1, 1]); only its goal handling is left out — its dict observation
``{observation, achieved_goal, desired_goal}``, its 0.45 goal radius and its own goal and
reset draws — because prefekf chooses the goals and computes D4RL's rewards itself
(:mod:`prefekf.data.datasets.maze_layout`).

:class:`Maze2DEnv` is the evaluation environment (registered with gymnasium as
``prefekf/maze2d-<maze>[-dense]-v0``; a dataset names it as
``prefekf.data.datasets.maze_env:prefekf/maze2d-umaze-v0``, a form ``gymnasium.make``
imports this module for): D4RL's maze2d evaluation — the goal fixed at D4RL's target cell
(:data:`~prefekf.data.datasets.maze_layout.EVAL_GOAL_CELLS`), a reset at a uniformly drawn
free cell's centre moved by ``U(−0.1, 0.1)`` per coordinate with velocity ``N(0, 0.1²)``
(D4RL ``MazeEnv.reset_model``), never terminating; the reward of a step is that of the
observation after it (D4RL's environment), and the observation is the 6-d
``[x, y, vx, vy, goal_x, goal_y]``. Episode lengths are D4RL's
(:data:`~prefekf.data.datasets.maze_layout.MAX_EPISODE_STEPS`).

gymnasium-robotics is imported only here, when a maze is simulated.
"""

from __future__ import annotations

import contextlib
import io
import logging
from typing import Any

import gymnasium
import numpy as np
from gymnasium import spaces

from .base import DatasetError
from .maze_layout import EVAL_GOAL_CELLS, MAX_EPISODE_STEPS, MAZES, MazeLayout, goal_rewards
from .maze_recipe import maze_env_id

__all__ = ["Maze2DEnv", "PointMass", "maze_map", "reference_returns", "register_envs"]

log = logging.getLogger(__name__)


def _maze_module() -> Any:
    """gymnasium-robotics' maze maps and PointMaze (its import-time notice on stderr, about
    Adroit reward versions, goes to the log)."""
    try:
        with contextlib.redirect_stderr(io.StringIO()) as notice:
            import gymnasium_robotics.envs.maze.maps as maps
            from gymnasium_robotics.envs.maze import point_maze
        if notice.getvalue().strip():
            log.debug("gymnasium-robotics: %s", notice.getvalue().strip())
    except ImportError as exc:
        raise DatasetError("the Maze2D tasks need gymnasium-robotics, part of prefekf's core install: "
                           f"pip install 'gymnasium-robotics>=1.4.2,<1.5' ({' '.join(str(exc).split())})") from exc
    return maps, point_maze


def maze_map(maze: str) -> list[list[int]]:
    """gymnasium-robotics' map of ``maze`` (a key of :data:`MAZES`) as rows of 0/1."""
    if maze not in MAZES:
        raise ValueError(f"maze {maze!r}: unknown (known: {', '.join(MAZES)})")
    maps, _ = _maze_module()
    return [[1 if c == 1 else 0 for c in row] for row in getattr(maps, MAZES[maze])]


class PointMass:
    """PointMaze's point mass in one maze (module docstring); state float64 ``qpos [2]``,
    ``qvel [2]``."""

    def __init__(self, maze: str):
        self.layout = MazeLayout.from_map(maze_map(maze))
        _, point_maze = _maze_module()
        self._maze_env = point_maze.PointMazeEnv(maze_map=self.layout.to_map(), continuing_task=True, reset_target=False)
        self._point = self._maze_env.point_env
        self.dt = float(self._point.dt)

    @property
    def qpos(self) -> np.ndarray:
        return self._point.data.qpos

    @property
    def qvel(self) -> np.ndarray:
        return self._point.data.qvel

    def set_state(self, qpos: np.ndarray, qvel: np.ndarray) -> None:
        self._point.set_state(np.asarray(qpos, np.float64), np.asarray(qvel, np.float64))

    def set_goal_marker(self, goal: np.ndarray) -> None:
        """Move PointMaze's target site (only what a rendering shows)."""
        self._maze_env.goal = np.asarray(goal, np.float64).copy()
        self._maze_env.update_target_site_pos()

    def step(self, action: np.ndarray) -> None:
        """One PointMaze step (``PointEnv.step``: clip the action and the velocity, one
        MuJoCo step)."""
        self._point.step(np.asarray(action))

    def close(self) -> None:
        self._maze_env.close()


class Maze2DEnv(gymnasium.Env):
    """D4RL's maze2d evaluation on PointMaze's point mass (module docstring): a flat 6-d
    observation, the goal fixed at ``goal_cell`` (default D4RL's target of ``maze``), the
    ``reward`` (``sparse`` / ``dense``) of the observation after each step."""

    metadata = {"render_modes": []}

    def __init__(self, maze: str = "umaze", reward: str = "sparse", goal_cell: tuple[int, int] | None = None):
        self.mass = PointMass(maze)
        self.maze, self.reward_kind = maze, reward
        cell = tuple(goal_cell) if goal_cell is not None else EVAL_GOAL_CELLS[maze]
        self.goal = self.mass.layout.cell_center(cell)  # type: ignore[arg-type]
        self.mass.set_goal_marker(self.goal)
        self.observation_space = spaces.Box(-np.inf, np.inf, (6,), np.float64)
        self.action_space = spaces.Box(-1.0, 1.0, (2,), np.float32)
        self._cells = self.mass.layout.free_cells()

    def _obs(self) -> np.ndarray:
        return np.concatenate([self.mass.qpos, self.mass.qvel, self.goal])

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        rng = self.np_random
        cell = self._cells[int(rng.integers(len(self._cells)))]
        qpos = self.mass.layout.cell_center(cell) + rng.uniform(-0.1, 0.1, 2)
        self.mass.set_state(qpos, rng.normal(0.0, 0.1, 2))
        return self._obs(), {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        self.mass.step(np.asarray(action, np.float64))
        obs = self._obs()
        return obs, float(goal_rewards(obs[None], self.reward_kind)[0]), False, False, {}

    def close(self) -> None:
        self.mass.close()


def register_envs() -> None:
    """Register every ``prefekf/maze2d-*-v0`` id with gymnasium (idempotent)."""
    for maze, steps in MAX_EPISODE_STEPS.items():
        for reward in ("sparse", "dense"):
            name = maze_env_id(maze, reward).split(":", 1)[1]
            if name not in gymnasium.registry:
                gymnasium.register(name, entry_point=f"{__name__}:Maze2DEnv", max_episode_steps=steps,
                                   kwargs={"maze": maze, "reward": reward}, disable_env_checker=True)



def reference_returns(maze: str, reward: str, reset_seeds: np.ndarray, *, seed: int = 0,
                      max_episode_steps: int | None = None) -> dict[str, list[float]]:
    """Returns of the generator's two reference controllers in :class:`Maze2DEnv` (D4RL's
    maze2d normalisation: a random and an expert policy), one episode per reset seed each:
    uniform random actions in [−1, 1] (from ``np.random.default_rng(seed)``) and the
    noise-free :class:`~prefekf.data.datasets.maze_planner.WaypointPlanner` to the fixed
    goal (its waypoint jitter from ``np.random.default_rng(seed)``), which holds the point
    at the goal once there.

    Returns:
        ``{"random_returns": [E floats], "best_returns": [E floats]}``.
    """
    from .maze_planner import WaypointPlanner

    steps = int(max_episode_steps or MAX_EPISODE_STEPS[maze])
    env = Maze2DEnv(maze, reward)
    try:
        rng_random, rng_plan = np.random.default_rng(int(seed)), np.random.default_rng(int(seed))
        out: dict[str, list[float]] = {"random_returns": [], "best_returns": []}
        for s in np.asarray(reset_seeds).reshape(-1):
            for key in ("random_returns", "best_returns"):
                obs, _ = env.reset(seed=int(s))
                planner = WaypointPlanner(env.mass.layout)
                planner.set_goal(env.goal, obs[:2], rng_plan)
                total = 0.0
                for _ in range(steps):
                    a = rng_random.uniform(-1.0, 1.0, 2) if key == "random_returns" else planner.action(obs[:2], obs[2:4], rng_plan)
                    obs, r, *_ = env.step(a.astype(np.float32))
                    total += r
                out[key].append(total)
    finally:
        env.close()
    return out


register_envs()
