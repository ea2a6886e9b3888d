"""What the person sees of a Maze2D segment: a top-down plot of the maze with the segment's
path and its goal, so that it is plain which of two segments gets closer to its goal or
reaches it (docs/annotate.md).

The server sends the plot's data as JSON (``GET /media/START-LENGTH.json``, media kind
``maze``) and the page draws it on a canvas: the walls, the goal with the sparse reward's
radius around it (0.5, :mod:`prefekf.data.datasets.maze_layout`), the path as a line from
the start (hollow dot) to a dot that moves along it in real time, and under the maze the
distance to the goal at the first and last step, the closest distance and the steps
within the radius. A segment whose goal changes midway (the point reached one goal and
set off to the next, :mod:`prefekf.data.datasets.maze_recipe`) shows each goal with the
part of the path that heads to it; the distances refer to the goal in effect at each step.
Nothing here needs MuJoCo or a renderer: everything comes from the stored observations
``[x, y, vx, vy, goal_x, goal_y]`` and the maze grid in the dataset's metadata.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ..data.datasets import TrajectoryDataset
from ..data.datasets.maze_layout import GOAL_RADIUS, MazeLayout, goal_distance, layout_of_metadata
from .records import Segment

__all__ = ["MAZE_TASK_TEXT", "MazeView", "maze_view"]

MAZE_TASK_TEXT = "Which one gets closer to its goal (the red dot), or reaches it?"


def maze_view(ds: TrajectoryDataset) -> "MazeView | None":
    """The maze plot of a Maze2D dataset (a maze grid in its metadata, 6-d observations),
    or None for any other dataset."""
    layout = layout_of_metadata(ds.metadata)
    if layout is None or ds.obs_dim != 6:
        return None
    return MazeView(ds, layout)


class MazeView:
    """The JSON of a segment's maze plot (module docstring)."""

    def __init__(self, ds: TrajectoryDataset, layout: MazeLayout, fps: float = 20.0):
        self.ds, self.layout, self.fps = ds, layout, float(fps)
        self.radius = float(ds.metadata.get("goal_radius", GOAL_RADIUS))

    def maze(self) -> dict[str, Any]:
        """The grid and where it lies: cell ``(i, j)`` spans ``x0 + j s … x0 + (j + 1) s`` and
        ``y0 − (i + 1) s … y0 − i s``."""
        lay = self.layout
        s = lay.scaling
        return {"walls": lay.to_map(), "rows": lay.rows, "cols": lay.cols, "cell": s, "x0": -lay.cols * s / 2.0,
                "y0": lay.rows * s / 2.0}

    def segment(self, seg: Segment) -> dict[str, Any]:
        """``{kind: "maze", start, length, fps, task, maze, path, goals, distance, summary}``:
        ``path`` ``[[x, y]] × length``, ``goals`` one ``{x, y, first, last}`` per goal in
        effect (step indices into the segment), ``distance`` to the goal of each step."""
        obs = np.asarray(self.ds.observations[seg.start: seg.start + seg.length], dtype=np.float64)
        dist = goal_distance(obs)
        change = np.flatnonzero(np.any(obs[1:, 4:6] != obs[:-1, 4:6], axis=1)) + 1
        bounds = [0, *change.tolist(), len(obs)]
        goals = [{"x": round(float(obs[a, 4]), 4), "y": round(float(obs[a, 5]), 4), "first": a, "last": b - 1}
                 for a, b in zip(bounds[:-1], bounds[1:])]
        within = int(np.sum(dist <= self.radius))
        summary = {"start_distance": round(float(dist[0]), 3), "end_distance": round(float(dist[-1]), 3),
                   "closest": round(float(dist.min()), 3), "steps_within_radius": within, "goal_changes": len(goals) - 1}
        return {"kind": "maze", "start": seg.start, "length": seg.length, "fps": self.fps, "task": MAZE_TASK_TEXT,
                "maze": self.maze(), "radius": self.radius, "path": np.round(obs[:, :2], 4).tolist(), "goals": goals,
                "distance": np.round(dist, 3).tolist(), "summary": summary}
