"""The annotation app's media for the Maze2D tasks: a top-down maze plot (JSON) of each
segment — walls, path, goal(s), distances — with or without rendering, no MuJoCo needed."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("gymnasium_robotics")

from prefekf.app import Media  # noqa: E402
from prefekf.app.maze_media import MAZE_TASK_TEXT  # noqa: E402
from prefekf.app.records import Segment, dataset_fingerprint  # noqa: E402
from prefekf.data.datasets import load_dataset  # noqa: E402
from prefekf.data.datasets.maze_generated import generate_maze  # noqa: E402
from prefekf.data.datasets.maze_layout import goal_distance  # noqa: E402


@pytest.fixture(scope="module")
def maze_file(tmp_path_factory):
    return generate_maze("maze2d-umaze", num_states=700, cache_dir=tmp_path_factory.mktemp("cache"))


@pytest.mark.parametrize("render", [True, False])
def test_maze_segments_are_top_down_plots(maze_file, render, tmp_path):
    ds = load_dataset(maze_file)
    m = Media(ds, dataset_fingerprint(ds), render=render, cache_dir=tmp_path)
    try:
        assert m.kind == "maze" and m.ext == "json" and "Maze2D" in m.reason and m.task_text == MAZE_TASK_TEXT
        assert m.name(Segment(0, 10, 50)) == "10-50.json" and m.parse("10-50.json") == Segment(0, 10, 50)
        assert m.parse("280-50.json") is None  # crosses the end of the first 300-step episode
        p = m.plot(Segment(0, 10, 50))
    finally:
        m.close()
    assert p["kind"] == "maze" and p["length"] == 50 and len(p["path"]) == 50 and p["radius"] == 0.5
    maze = p["maze"]
    assert (maze["rows"], maze["cols"]) == (5, 5) and maze["walls"][0] == [1] * 5 and maze["walls"][1][1] == 0
    assert (maze["x0"], maze["y0"], maze["cell"]) == (-2.5, 2.5, 1.0)
    obs = ds.observations[10:60]
    np.testing.assert_allclose(p["path"], obs[:, :2], atol=1e-4)
    np.testing.assert_allclose(p["distance"], goal_distance(obs), atol=1e-3)
    s = p["summary"]
    assert s["steps_within_radius"] == int(np.sum(goal_distance(obs) <= 0.5))
    assert s["start_distance"] == pytest.approx(goal_distance(obs)[0], abs=1e-3)


def test_a_segment_across_a_goal_switch_shows_both_goals(maze_file, tmp_path):
    ds = load_dataset(maze_file)
    goals = ds.observations[:, 4:6]
    switch = int(np.flatnonzero(np.any(goals[1:] != goals[:-1], axis=1))[0]) + 1
    start = max(0, switch - 20)
    m = Media(ds, dataset_fingerprint(ds), cache_dir=tmp_path)
    p = m.plot(Segment(0, start, 40))
    m.close()
    assert p["summary"]["goal_changes"] == 1 and len(p["goals"]) == 2
    first, second = p["goals"]
    assert (first["first"], first["last"], second["first"], second["last"]) == (0, switch - start - 1, switch - start, 39)
    assert [first["x"], first["y"]] == pytest.approx(goals[start].tolist(), abs=1e-4)
    assert [second["x"], second["y"]] == pytest.approx(goals[switch].tolist(), abs=1e-4)
    arrived = np.subtract(p["path"][switch - start], [first["x"], first["y"]])
    assert np.hypot(*arrived) < 0.1  # the first goal was reached where the second one starts


def test_the_page_draws_maze_plots():
    from importlib import resources

    js = (resources.files("prefekf.app") / "static" / "app.js").read_text()
    assert "class MazePair extends PlotPair" in js and 'left.kind === "maze"' in js
