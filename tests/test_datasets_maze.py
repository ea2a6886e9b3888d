"""The built-in Maze2D tasks: the maze geometry against gymnasium-robotics, the rewards
against hand-computed values, the planner reaching goals, the recipe's schema, pinned
arrays and determinism (also with NumPy's SIMD dispatch off), the cache and the registry,
ties and segments that straddle a goal switch."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

pytest.importorskip("gymnasium_robotics")

from prefekf.data.datasets import BUILTIN_TASKS, DatasetError, list_builtin, load_dataset  # noqa: E402
from prefekf.data.datasets import maze_generated as mzg  # noqa: E402
from prefekf.data.datasets.maze_env import PointMass, maze_map  # noqa: E402
from prefekf.data.datasets.maze_layout import EVAL_GOAL_CELLS, MAZES, MazeLayout, goal_rewards  # noqa: E402
from prefekf.data.datasets.maze_planner import WaypointPlanner  # noqa: E402
from prefekf.data.datasets.maze_recipe import RECIPE_VERSION, generate_maze_arrays  # noqa: E402

PINNED = dict(max_episode_steps=100)
#: sha256 prefixes of generate_maze_arrays(name, 0, 600, PINNED), recipe version 1
DIGESTS = {"maze2d-umaze": "b68429d231ee798c", "maze2d-medium": "858144cc23ec89af", "maze2d-large": "aae572e7071e4310"}


def _digest(arrays: dict) -> str:
    flat = {**{k: v for k, v in arrays.items() if k != "extra"}, **arrays["extra"]}
    h = hashlib.sha256()
    for k in sorted(flat):
        h.update(k.encode())
        h.update(np.ascontiguousarray(flat[k]).tobytes())
    return h.hexdigest()[:16]


def _pinned_digest(name: str) -> str:
    return _digest(generate_maze_arrays(name, 0, 600, dataclasses.replace(mzg.MAZE_TASKS[name], **PINNED))[0])


def _obs(pos, goal, vel=(0.0, 0.0)) -> np.ndarray:
    return np.array([[*pos, *vel, *goal]], dtype=np.float64)


@pytest.mark.parametrize("maze", sorted(MAZES))
def test_geometry_is_gymnasium_robotics_pointmaze(maze):
    lay = MazeLayout.from_map(maze_map(maze))
    mass = PointMass(maze)
    try:
        ref = mass._maze_env.maze  # gymnasium-robotics' own cell <-> xy conversion
        for cell in lay.free_cells():
            np.testing.assert_array_equal(lay.cell_center(cell), ref.cell_rowcol_to_xy(np.array(cell)))
            assert lay.cell_of(lay.cell_center(cell) + 0.49) == cell == tuple(ref.cell_xy_to_rowcol(lay.cell_center(cell)))
        assert not lay.walls[EVAL_GOAL_CELLS[maze]]
        assert mass.dt == pytest.approx(0.01)
    finally:
        mass.close()


def test_shortest_paths_on_the_u_maze():
    lay = MazeLayout.from_map(maze_map("umaze"))
    assert lay.free_cells() == [(1, 1), (1, 2), (1, 3), (2, 3), (3, 1), (3, 2), (3, 3)]
    assert lay.shortest_path((3, 1), (1, 1)) == [(3, 1), (3, 2), (3, 3), (2, 3), (1, 3), (1, 2), (1, 1)]
    d = lay.distances_to((1, 1))
    assert d[3, 1] == 6 and d[1, 1] == 0 and d[0, 0] == -1
    with pytest.raises(ValueError, match="wall"):
        lay.distances_to((0, 0))


def test_rewards_against_hand_computed_values():
    goal = (1.0, -2.0)
    rows = np.concatenate([_obs(goal, goal), _obs((1.5, -2.0), goal), _obs((1.5000001, -2.0), goal),
                           _obs((4.0, 2.0), goal), _obs((1.3, -1.6), goal, vel=(9.0, -9.0))])
    np.testing.assert_array_equal(goal_rewards(rows, "sparse"), [1.0, 1.0, 0.0, 0.0, 1.0])  # d = 0, 0.5, >0.5, 5, 0.5
    np.testing.assert_allclose(goal_rewards(rows, "dense"),
                               [1.0, 0.6065306597126334, 0.6065306, 0.006737946999085467, 0.6065306597126334], rtol=1e-7)
    with pytest.raises(ValueError, match="sparse"):
        goal_rewards(rows, "shaped")


@pytest.mark.parametrize("maze", ["umaze", "large"])
def test_planner_reaches_every_goal_with_and_without_noise(maze):
    mass = PointMass(maze)
    lay, rng = mass.layout, np.random.default_rng(0)
    try:
        cells = lay.free_cells()
        far = max(cells, key=lambda c: lay.distances_to(c)[cells[0]])  # the cell farthest from the first one
        for noise, limit in ((0.0, 400 * lay.distances_to(far)[cells[0]]), (0.5, 4000)):
            mass.set_state(lay.cell_center(cells[0]), np.zeros(2))
            planner = WaypointPlanner(lay)
            planner.set_goal(lay.cell_center(far), mass.qpos.copy(), rng)
            for t in range(limit):
                if planner.reached(mass.qpos.copy()):
                    break
                a = planner.action(mass.qpos.copy(), mass.qvel.copy(), rng) + noise * rng.standard_normal(2)
                mass.step(np.clip(a, -1, 1))
            assert planner.reached(mass.qpos.copy()), (maze, noise, t, mass.qpos)
    finally:
        mass.close()


def test_recipe_schema_goals_and_rewards():
    recipe = dataclasses.replace(mzg.MAZE_TASKS["maze2d-umaze"], **PINNED)
    arrays, md = generate_maze_arrays("maze2d-umaze", 0, 600, recipe)
    obs, nxt, ex = arrays["observations"], arrays["next_observations"], arrays["extra"]
    assert obs.shape == (600, 6) and obs.dtype == np.float32 and arrays["actions"].shape == (600, 2)
    np.testing.assert_array_equal(obs[:, :2], arrays["qpos"].astype(np.float32))
    np.testing.assert_array_equal(obs[:, 2:4], arrays["qvel"].astype(np.float32))
    np.testing.assert_array_equal(obs[:, 4:], ex["infos/goal"].astype(np.float32))
    np.testing.assert_array_equal(nxt[:-1, :4], obs[1:, :4])  # one trajectory, never reset (also across episode cuts)
    np.testing.assert_array_equal(nxt[:, 4:], obs[:, 4:])  # a transition's successor keeps its goal
    assert np.all(np.abs(arrays["actions"]) <= 1.0)
    assert not arrays["terminals"].any() and np.flatnonzero(arrays["timeouts"]).tolist() == [99, 199, 299, 399, 499, 599]
    stored = obs.astype(np.float64)
    np.testing.assert_array_equal(arrays["rewards"], goal_rewards(stored, "sparse").astype(np.float32))
    np.testing.assert_array_equal(ex["infos/reward_sparse"], arrays["rewards"])
    np.testing.assert_array_equal(ex["infos/reward_dense"], goal_rewards(stored, "dense").astype(np.float32))
    switches = np.flatnonzero(np.diff(ex["infos/goal_id"])) + 1
    assert len(switches) == md["goals_reached"] + md["goals_abandoned"] >= 3 and md["goals_abandoned"] == 0
    d_before = np.hypot(*(arrays["qpos"][switches] - ex["infos/goal"][switches - 1]).T)
    assert np.all(d_before < 0.1)  # a goal is replaced when the point is within 0.1 of it
    lay = MazeLayout.from_map(md["maze_map"])
    assert all(lay.cell_of(ex["infos/goal"][s]) != lay.cell_of(ex["infos/goal"][s - 1]) for s in switches)
    assert md["env_id"].endswith(":prefekf/maze2d-umaze-v0") and md["observation_names"][4:] == ["goal_x", "goal_y"]


@pytest.mark.parametrize("name", sorted(DIGESTS))
def test_recipe_arrays_are_unchanged(name):
    assert _pinned_digest(name) == DIGESTS[name]


@pytest.mark.slow
def test_arrays_do_not_depend_on_numpys_simd_kernels():
    """The dense reward's exp is the C library's: with every NumPy SIMD target this CPU
    supports switched off, the arrays (both rewards included) are the same."""
    from numpy._core._multiarray_umath import __cpu_dispatch__, __cpu_features__

    found = [f for f in __cpu_dispatch__ if __cpu_features__.get(f)]
    code = ("import json, sys; sys.path.insert(0, sys.argv[1]); import test_datasets_maze as t; "
            "print(json.dumps({'maze2d-umaze': t._pinned_digest('maze2d-umaze')}))")
    env = {**os.environ, "NPY_DISABLE_CPU_FEATURES": " ".join(found)}
    r = subprocess.run([sys.executable, "-c", code, os.path.dirname(__file__)], env=env, capture_output=True, text=True, check=True)
    assert json.loads(r.stdout.strip().splitlines()[-1]) == {"maze2d-umaze": DIGESTS["maze2d-umaze"]}


def test_cache_registry_and_the_dense_twin(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    calls = []
    real = mzg.generate_maze_arrays
    monkeypatch.setattr(mzg, "generate_maze_arrays", lambda *a, **k: calls.append(1) or real(*a, **k))
    assert {"maze2d-umaze", "maze2d-medium-dense", "maze2d-large"} <= set(BUILTIN_TASKS)
    rows = {b["name"]: b for b in list_builtin(cache_dir=tmp_path)}
    assert rows["maze2d-large-dense"]["kind"] == "generated" and rows["maze2d-umaze"]["cached"] is False
    ds = load_dataset("maze2d-umaze", num_states=700, cache_dir=tmp_path)
    dense = load_dataset("maze2d-umaze-dense", num_states=700, cache_dir=tmp_path)
    assert len(calls) == 2 and ds.source == "builtin:maze2d-umaze" and ds.obs_dim == 6
    assert ds.lengths.tolist() == [300, 300, 100]  # D4RL's umaze episodes of 300 steps, the last one cut
    np.testing.assert_array_equal(ds.observations, dense.observations)  # same trajectories, other reward
    np.testing.assert_array_equal(dense.rewards, goal_rewards(dense.observations, "dense").astype(np.float32))
    path = Path(ds.metadata["cache_path"])
    assert path.name == f"maze2d-umaze-seed0-n700-r{RECIPE_VERSION}.hdf5"
    load_dataset("maze2d-umaze", num_states=700, cache_dir=tmp_path)
    assert len(calls) == 2  # reused
    with h5py.File(path, "r") as f:
        assert {"infos/goal", "infos/qpos", "infos/qvel", "infos/reward_sparse", "infos/reward_dense"} <= set(
            f"infos/{k}" for k in f["infos"])
    path.write_bytes(b"\x00broken" * 50)
    load_dataset("maze2d-umaze", num_states=700, cache_dir=tmp_path)
    assert len(calls) == 3  # a damaged file is regenerated
    with pytest.raises(DatasetError, match="unknown Maze2D task"):
        mzg.cached_path("maze2d-open")
    with pytest.raises(ValueError, match="noise"):
        mzg.cached_path("maze2d-umaze", noise=-1)


def test_ties_are_coin_flips_and_straddling_segments_stay(tmp_path: Path):
    """Sparse returns tie (mostly at 0); the oracle answers a tie with p = ½ (a fair coin),
    the pool keeps tie pairs, flip rates leave them out; segments across a goal switch
    stay in the pool with the return of each step's own goal."""
    import prefekf
    from prefekf.data.oracles import make_annotator, segment_true_returns

    ds = load_dataset("maze2d-large", num_states=3000, cache_dir=tmp_path)
    task = prefekf.prepare_task(prefekf.RunConfig(dataset="maze2d-large", pool_size=2000, test_size=500), ds)
    ra, rb = segment_true_returns(ds, task.pool)
    tie = ra == rb
    assert 0.2 < tie.mean() < 0.95 and np.all(ra[tie] >= 0)
    np.testing.assert_array_equal(make_annotator(ds, task.pool).oracle.probs(ra[tie], rb[tie]), 0.5)
    assert abs(task.pool_y[tie].mean() - 0.5) < 0.05  # a fair coin on the ties
    with h5py.File(ds.metadata["cache_path"], "r") as f:
        gid = f["infos/goal_id"][()]
    straddle = gid[task.pool.a_start] != gid[task.pool.a_start + task.pool.a_len - 1]
    assert straddle.any()
    i = int(np.flatnonzero(straddle)[0])
    rows = slice(int(task.pool.a_start[i]), int(task.pool.a_start[i] + task.pool.a_len[i]))
    assert ra[i] == goal_rewards(ds.observations[rows], "sparse").sum() > 0  # the arrival counts


def test_oracle_ties_equal_answers_one_half_on_ties_for_the_learner_only(tmp_path: Path):
    """``--oracle-ties equal``: the warm-up and pool labels of tie pairs are ½ (a person's
    "equal"), every other label is the same draw as with the default coin, and the test
    labels are unchanged (coin flips on ties), so test metrics compare across the two; a
    config without the setting names the same run as before it existed."""
    import prefekf
    from prefekf.data.oracles import segment_true_returns
    from prefekf.learning.config import config_from_dict

    ds = load_dataset("maze2d-umaze", num_states=3000, cache_dir=tmp_path)
    coin_cfg = prefekf.RunConfig(dataset="maze2d-umaze", pool_size=2000, test_size=500)
    equal_cfg = coin_cfg.replace(oracle_ties="equal")
    coin, equal = prefekf.prepare_task(coin_cfg, ds), prefekf.prepare_task(equal_cfg, ds)
    ra, rb = segment_true_returns(ds, coin.pool)
    tie = ra == rb
    assert 0.1 < tie.mean() < 0.9
    np.testing.assert_array_equal(equal.pool_y[tie], 0.5)
    np.testing.assert_array_equal(equal.pool_y[~tie], coin.pool_y[~tie])
    wa, wb = segment_true_returns(ds, coin.warmup)
    np.testing.assert_array_equal(equal.warmup_y, np.where(wa == wb, 0.5, coin.warmup_y))
    np.testing.assert_array_equal(equal.test_y, coin.test_y)
    assert set(np.unique(equal.test_y)) <= {0.0, 1.0}
    # the setting is new: a record without it is the coin, and the coin is left out of a run's name
    assert "oracle_ties" not in coin_cfg.identity()["task"] and equal_cfg.identity()["task"]["oracle_ties"] == "equal"
    tree = coin_cfg.to_dict()
    del tree["task"]["oracle_ties"]
    assert config_from_dict(tree).task.oracle_ties == "coin"
    with pytest.raises(Exception, match="oracle_ties"):
        prefekf.RunConfig(oracle_ties="maybe")


def test_the_reference_build_is_recorded_for_every_maze_task():
    from prefekf.data.datasets.maze_generated import MAZE_TASKS
    from prefekf.data.datasets.reference_builds import reference_checksums

    for name in MAZE_TASKS:
        for seed in (0, 1):
            sums = reference_checksums(name, seed)
            assert sums is not None and {"observations", "rewards", "infos/goal", "infos/reward_dense"} <= set(sums), name
    assert reference_checksums("maze2d-umaze", 0)["observations"] == reference_checksums("maze2d-umaze-dense", 0)["observations"]
    assert reference_checksums("maze2d-umaze", 0)["rewards"] != reference_checksums("maze2d-umaze-dense", 0)["rewards"]
