"""The generation recipe of the built-in Maze2D tasks (version :data:`RECIPE_VERSION`), the
way D4RL made its maze2d data (Fu et al. 2020, ``scripts/generation/generate_maze2d_datasets.py``).

Exactly:

1. **Simulator.** gymnasium-robotics' PointMaze point mass in the task's maze
   (:class:`prefekf.data.datasets.maze_env.PointMass`; U, medium or large layout).
2. **Start.** A free cell drawn uniformly, its centre moved by ``U(−0.1, 0.1)`` per
   coordinate, velocity ``N(0, 0.1²)`` (D4RL's reset).
3. **Goals.** A sequence of random goals, never resetting the point between them: each
   goal is the centre of a free cell drawn uniformly among those other than the point's
   own, moved by ``U(−0.1, 0.1)`` per coordinate (D4RL's ``set_target``). A goal is
   replaced by the next when the point is within 0.1 of it (reached) or after
   ``max_goal_steps`` steps (abandoned; counted in the metadata).
4. **Controller.** :class:`prefekf.data.datasets.maze_planner.WaypointPlanner` (shortest
   path over cells, PD towards jittered cell centres) plus Gaussian action noise:
   ``a = clip(a_PD + noise · ε, −1, 1)``, ``ε ~ N(0, I)``, ``noise = 0.5`` (D4RL's noisy
   maze2d data).
5. **Episodes.** The one long trajectory is cut into episodes of D4RL's length
   (``max_episode_steps``: 300 umaze, 600 medium, 800 large); the last step of each is a
   ``timeout`` (also the last stored step); nothing is terminal. The point is not reset at
   a cut.
6. **Determinism.** ``np.random.SeedSequence(seed)`` spawns a planning stream (start,
   goals, waypoint jitter) and a noise stream (all ``ε`` drawn up front, one row per
   step). The generator's arithmetic has no transcendental function except the dense
   reward's ``exp``, the C library's scalar one (:mod:`prefekf.data.datasets.maze_layout`),
   so the arrays do not depend on NumPy's run-time SIMD dispatch; the simulation is
   MuJoCo's.

Each step stores, in the D4RL schema: ``observations`` (``[x, y, vx, vy, goal_x,
goal_y]`` before the step), ``actions``, ``rewards`` (the task's reward — ``sparse`` or
``dense`` — of the stored observation, :func:`~prefekf.data.datasets.maze_layout.goal_rewards`),
``terminals``, ``timeouts``, ``next_observations`` (the state after the step with the
*same* goal, so a transition's reward and its successor refer to one goal; at a goal
switch it differs from the next row's observation), ``infos/qpos``, ``infos/qvel``,
``infos/goal`` (D4RL's names), ``infos/goal_id`` (the goal's number in the sequence),
``infos/reward_sparse`` and ``infos/reward_dense`` (both rewards, whichever the task names).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from .d4rl_hdf5 import split_episodes
from .maze_layout import EVAL_GOAL_CELLS, GOAL_RADIUS, OBS_NAMES, MazeLayout, goal_rewards
from .maze_planner import WaypointPlanner

__all__ = ["RECIPE_VERSION", "MazeRecipe", "generate_maze_arrays", "maze_env_id", "maze_recipe_identity"]

RECIPE_VERSION = 1
_ENV_MODULE = "prefekf.data.datasets.maze_env"


def maze_env_id(maze: str, reward: str) -> str:
    """The gymnasium id of a task's evaluation environment
    (:class:`prefekf.data.datasets.maze_env.Maze2DEnv`), in the ``module:id`` form that
    makes ``gymnasium.make`` import, and so register, it."""
    return f"{_ENV_MODULE}:prefekf/maze2d-{maze}{'' if reward == 'sparse' else '-' + reward}-v0"


@dataclass(frozen=True)
class MazeRecipe:
    """Generation settings of one Maze2D task (module docstring)."""

    maze: str
    reward: str
    description: str
    max_episode_steps: int
    noise: float = 0.5
    max_goal_steps: int = 2000

    @property
    def env_id(self) -> str:
        return maze_env_id(self.maze, self.reward)


def maze_recipe_identity(name: str, seed: int, num_states: int, recipe: MazeRecipe) -> dict[str, Any]:
    """The metadata that identifies a generated file (another value: another recipe or settings)."""
    return {"name": name, "env_id": recipe.env_id, "recipe": "maze2d-waypoint-planner",
            "recipe_version": RECIPE_VERSION, "seed": int(seed), "num_states": int(num_states), "maze": recipe.maze,
            "reward": recipe.reward, "max_episode_steps": int(recipe.max_episode_steps), "noise": float(recipe.noise),
            "max_goal_steps": int(recipe.max_goal_steps)}


class _Goals:
    """The goal sequence (step 3 of the module docstring)."""

    def __init__(self, layout: MazeLayout, rng: np.random.Generator):
        self.layout, self.rng, self.cells = layout, rng, layout.free_cells()
        self.goal, self.id, self.steps = np.zeros(2), -1, 0
        self.reached, self.abandoned, self.durations = 0, 0, []

    def next(self, position: np.ndarray, planner: WaypointPlanner) -> None:
        here = self.layout.cell_of(position)
        others = [c for c in self.cells if c != here]
        cell = others[int(self.rng.integers(len(others)))]
        self.goal = self.layout.cell_center(cell) + self.rng.uniform(-0.1, 0.1, 2)
        if self.id >= 0:
            self.durations.append(self.steps)
        self.id, self.steps = self.id + 1, 0
        planner.set_goal(self.goal, position, self.rng)


def _simulate(recipe: MazeRecipe, seed: int, num_states: int) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Steps 1–4: the per-step arrays of the one long trajectory, and counts."""
    from .maze_env import PointMass

    mass = PointMass(recipe.maze)
    try:
        lay = mass.layout
        ss_plan, ss_noise = np.random.SeedSequence(int(seed)).spawn(2)
        rng, eps = np.random.default_rng(ss_plan), np.random.default_rng(ss_noise).standard_normal((num_states, 2))
        cells = lay.free_cells()
        start = lay.cell_center(cells[int(rng.integers(len(cells)))]) + rng.uniform(-0.1, 0.1, 2)
        mass.set_state(start, rng.normal(0.0, 0.1, 2))
        planner, goals = WaypointPlanner(lay), _Goals(lay, rng)
        goals.next(mass.qpos.copy(), planner)
        out = {k: np.zeros((num_states, w)) for k, w in (("qpos", 2), ("qvel", 2), ("goal", 2), ("next", 4))}
        out["act"], out["goal_id"] = np.zeros((num_states, 2), np.float32), np.zeros(num_states, np.int32)
        for t in range(num_states):
            p, v = mass.qpos.copy(), mass.qvel.copy()
            if planner.reached(p) or goals.steps >= recipe.max_goal_steps:
                goals.reached += int(planner.reached(p))
                goals.abandoned += int(not planner.reached(p))
                goals.next(p, planner)
            a = np.clip(planner.action(p, v, rng) + recipe.noise * eps[t], -1.0, 1.0).astype(np.float32)
            out["qpos"][t], out["qvel"][t], out["goal"][t], out["goal_id"][t], out["act"][t] = p, v, goals.goal, goals.id, a
            mass.step(a)
            out["next"][t] = np.concatenate([mass.qpos, mass.qvel])
            goals.steps += 1
    finally:
        mass.close()
    counts = {"goals_reached": goals.reached, "goals_abandoned": goals.abandoned, "replans": planner.replans,
              "goal_steps": goals.durations, "dt": mass.dt, "layout": lay}
    return out, counts


def _episode_flags(num_states: int, length: int) -> np.ndarray:
    """Step 5: a timeout after every ``length``-th step and after the last."""
    timeouts = np.zeros(num_states, dtype=bool)
    timeouts[length - 1:: length] = True
    timeouts[-1] = True
    return timeouts


def generate_maze_arrays(name: str, seed: int, num_states: int, recipe: MazeRecipe
                         ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Run the whole recipe; returns the D4RL arrays and the metadata dict."""
    t0 = time.perf_counter()
    sim, counts = _simulate(recipe, int(seed), int(num_states))
    obs = np.concatenate([sim["qpos"], sim["qvel"], sim["goal"]], axis=1).astype(np.float32)
    nxt = np.concatenate([sim["next"], sim["goal"]], axis=1).astype(np.float32)
    stored = obs.astype(np.float64)  # the rewards are those of the observations as stored (float32)
    rewards = {kind: goal_rewards(stored, kind).astype(np.float32) for kind in ("sparse", "dense")}
    arrays = {
        "observations": obs, "actions": sim["act"], "rewards": rewards[recipe.reward],
        "terminals": np.zeros(num_states, dtype=bool), "timeouts": _episode_flags(int(num_states), recipe.max_episode_steps),
        "next_observations": nxt, "qpos": sim["qpos"], "qvel": sim["qvel"],
        "extra": {"infos/goal": sim["goal"], "infos/goal_id": sim["goal_id"], "infos/reward_sparse": rewards["sparse"],
                  "infos/reward_dense": rewards["dense"]},
    }
    return arrays, _metadata(name, seed, num_states, recipe, arrays, counts, time.perf_counter() - t0)


def _metadata(name: str, seed: int, num_states: int, recipe: MazeRecipe, arrays: dict[str, Any], counts: dict[str, Any],
              seconds: float) -> dict[str, Any]:
    """Identity, the maze, what the reader and the app need, counts and return statistics."""
    starts, lengths = split_episodes(arrays["terminals"] | arrays["timeouts"])
    csum = np.concatenate([[0.0], np.cumsum(arrays["rewards"], dtype=np.float64)])
    rets = csum[starts + lengths] - csum[starts]
    q = np.quantile(rets, [0.0, 0.1, 0.5, 0.9, 1.0])
    steps = np.asarray(counts["goal_steps"] or [0])
    lay: MazeLayout = counts["layout"]
    return {
        **maze_recipe_identity(name, seed, num_states, recipe),
        "description": recipe.description,
        "recipe_module": "prefekf.data.datasets.maze_recipe",
        "maze_map": lay.to_map(), "maze_size_scaling": lay.scaling, "eval_goal_cell": list(EVAL_GOAL_CELLS[recipe.maze]),
        "goal_radius": GOAL_RADIUS, "observation_names": list(OBS_NAMES), "dt": counts["dt"],
        "goals_reached": counts["goals_reached"], "goals_abandoned": counts["goals_abandoned"],
        "replans": counts["replans"], "goal_steps_median": float(np.median(steps)),
        "sparse_reward_share": float(np.mean(arrays["extra"]["infos/reward_sparse"])),
        "num_trajectories": int(len(rets)),
        "return_quantiles": {"min": float(q[0]), "p10": float(q[1]), "p50": float(q[2]), "p90": float(q[3]), "max": float(q[4])},
        "return_mean": float(rets.mean()),
        "generation_seconds": round(seconds, 3),
    }
