"""The waypoint planner that drives the point mass of the Maze2D tasks (the controller of
D4RL's maze2d data, Fu et al. 2020, ``pointmaze/waypoint_controller.py``: waypoints over
the maze grid, a PD controller towards the next one).

For a goal position ``g`` the planner takes a shortest path over free cells from the
point's cell to ``g``'s cell (:meth:`MazeLayout.shortest_path`), and its waypoints are
the centres of the path's cells after the first, each moved by ``U(−jitter, jitter)`` per
coordinate, then ``g`` itself. The action towards the current waypoint ``w`` at position
``p`` and velocity ``v``::

    a = clip(kp (w − p) − kd v, −1, 1)         kp = 10, kd = 1 (D4RL's gains)

The waypoint advances once ``‖w − p‖ < waypoint_radius`` (0.1, D4RL's ``solve_thresh``);
the goal counts as reached at ``‖g − p‖ < reach_radius`` (0.1). If the point leaves the
path (action noise can push it into a side cell), the planner replans from the cell it
is in. Only additions, products, comparisons and ``clip`` — no transcendental function —
so the actions are the same on every CPU.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .maze_layout import MazeLayout

__all__ = ["PlannerGains", "WaypointPlanner"]


@dataclass(frozen=True)
class PlannerGains:
    """Gains and radii of :class:`WaypointPlanner` (module docstring)."""

    kp: float = 10.0
    kd: float = 1.0
    waypoint_radius: float = 0.1
    reach_radius: float = 0.1
    jitter: float = 0.1


def _sq(d: np.ndarray) -> float:
    return float(d[0] * d[0] + d[1] * d[1])


class WaypointPlanner:
    """Waypoints to one goal at a time and the PD action towards the next (module docstring).

    The jitter of the waypoints is drawn from the ``rng`` given to :meth:`set_goal` (and
    again at a replan), so a fixed generator gives a fixed path.
    """

    def __init__(self, layout: MazeLayout, gains: PlannerGains = PlannerGains()):
        self.layout, self.gains = layout, gains
        self.goal = np.zeros(2)
        self._cells: list[tuple[int, int]] = []
        self._points: list[np.ndarray] = []
        self._index = 0
        self.replans = 0

    def set_goal(self, goal: np.ndarray, position: np.ndarray, rng: np.random.Generator) -> None:
        """Plan from ``position`` to ``goal`` (float64 ``[2]`` each)."""
        self.goal = np.asarray(goal, dtype=np.float64).copy()
        self._plan(position, rng)

    def _plan(self, position: np.ndarray, rng: np.random.Generator) -> None:
        lay = self.layout
        cells = lay.shortest_path(lay.cell_of(position), lay.cell_of(self.goal))
        j = self.gains.jitter
        points = [lay.cell_center(c) + rng.uniform(-j, j, 2) for c in cells[1:-1]]
        self._cells, self._points, self._index = cells, [*points, self.goal], 0

    @property
    def waypoint(self) -> np.ndarray:
        """The waypoint the point is steered to now, float64 ``[2]``."""
        return self._points[self._index]

    def reached(self, position: np.ndarray) -> bool:
        """Whether the point is within ``reach_radius`` of the goal."""
        r = self.gains.reach_radius
        return _sq(self.goal - position) < r * r

    def action(self, position: np.ndarray, velocity: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """The PD action float64 ``[2]`` at this state (advancing or replanning first;
        ``rng`` draws the jitter of a replan)."""
        p = np.asarray(position, dtype=np.float64)
        cell = self.layout.cell_of(p)
        if cell not in self._cells[self._index: self._index + 2]:  # off the path: plan from here
            self.replans += 1
            self._plan(p, rng)
        r = self.gains.waypoint_radius
        while self._index < len(self._points) - 1 and _sq(self._points[self._index] - p) < r * r:
            self._index += 1
        g = self.gains
        return np.clip(g.kp * (self.waypoint - p) - g.kd * np.asarray(velocity, dtype=np.float64), -1.0, 1.0)
