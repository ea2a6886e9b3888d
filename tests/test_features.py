"""The reward model's input features (prefekf.data.features): the goal-relative columns
against hand-computed values and the maze module's own distance, which datasets get which,
the errors, and that a maze run's learned reward is still a function of the raw
observation — in the run and loaded back from its directory."""

from __future__ import annotations

import numpy as np
import pytest

import prefekf
from prefekf.data.datasets import make_synthetic
from prefekf.data.features import FeatureError, feature_names, input_features, resolve_features
from prefekf.data.pairs import fit_normalizer_rows


def test_goal_relative_columns_by_hand():
    obs = np.array([[1.0, 2.0, 0.5, -0.5, 4.0, 6.0], [0.0, 0.0, 0.0, 0.0, -3.0, 4.0]], np.float32)
    f = input_features("goal-relative", obs)
    assert f.dtype == np.float32 and f.shape == (2, 9)
    np.testing.assert_array_equal(f[:, :6], obs)
    np.testing.assert_array_equal(f[:, 6:], [[3.0, 4.0, 5.0], [-3.0, 4.0, 5.0]])
    assert feature_names("goal-relative", ["x", "y", "vx", "vy", "goal_x", "goal_y"])[6:] == ["goal_dx", "goal_dy",
                                                                                              "goal_distance"]
    with pytest.raises(FeatureError, match=r"Maze2D observations \[n, 6\], got shape \(2, 5\)"):
        input_features("goal-relative", obs[:, :5])


def test_the_observation_itself_is_normalised_as_before():
    ds = make_synthetic(seed=0)
    rows = np.arange(0, ds.num_states, 3)
    norm = fit_normalizer_rows(ds.observations, rows)
    x = ds.observations[rows].astype(np.float64)
    assert norm.features == "observation"
    np.testing.assert_allclose(norm.mean, x.mean(0), rtol=1e-6, atol=1e-7)
    np.testing.assert_array_equal(norm(ds.observations), ((ds.observations - norm.mean) / norm.std).astype(np.float32))
    assert resolve_features("auto", ds) == "observation"
    with pytest.raises(FeatureError, match="task.features='goal-relative' needs a Maze2D dataset"):
        resolve_features("goal-relative", ds)


gym_robotics = pytest.importorskip("gymnasium_robotics")

from prefekf.data.datasets import load_dataset  # noqa: E402
from prefekf.data.datasets.maze_generated import generate_maze  # noqa: E402
from prefekf.data.datasets.maze_layout import goal_distance  # noqa: E402

TINY = dict(segment_length=20, pool_size=300, test_size=100, budget=2, warmup=3, num_samples=8,
            method_options={"subspace_dim": 10})


@pytest.fixture(scope="module")
def maze(tmp_path_factory):
    return load_dataset(generate_maze("maze2d-umaze", num_states=1500, cache_dir=tmp_path_factory.mktemp("cache")))


def test_mazes_get_goal_relative_features_fitted_on_training_states(maze):
    assert resolve_features("auto", maze) == resolve_features("goal-relative", maze) == "goal-relative"
    assert resolve_features("observation", maze) == "observation"
    task = prefekf.prepare_task(prefekf.RunConfig(dataset=maze.source, seed=0, **TINY), maze)
    assert task.normalizer.features == "goal-relative" and task.states.shape == (maze.num_states, 9)
    # the distance column, un-normalised, is the maze module's own goal distance (the reward's)
    distance = task.states[:, 8].astype(np.float64) * task.normalizer.std[8] + task.normalizer.mean[8]
    np.testing.assert_allclose(distance, goal_distance(maze.observations), rtol=1e-5, atol=1e-5)
    plain = prefekf.prepare_task(prefekf.RunConfig(dataset=maze.source, seed=0, features="observation", **TINY), maze)
    np.testing.assert_array_equal(task.states[:, :6], plain.states)  # same statistics for the shared columns


@pytest.fixture(scope="module")
def maze_run(maze, tmp_path_factory):
    """(the run's result, its directory): one tiny maze run the tests below share."""
    path = tmp_path_factory.mktemp("maze-run") / "run"
    return prefekf.run(prefekf.RunConfig(dataset=maze.source, seed=0, **TINY), path), path


def test_a_maze_run_rewards_raw_observations_and_loads_back(maze, maze_run):
    res, path = maze_run
    assert res.model.obs_dim == 9 and res.summary["reward_quality"]["epic"] is not None
    obs = maze.observations[:500]
    mean, std = res.reward_function()(obs)
    loaded = prefekf.load_run(path)
    assert loaded.normalizer.features == "goal-relative"
    mean2, std2 = loaded.reward_function()(obs)
    np.testing.assert_array_equal(mean, mean2)
    np.testing.assert_array_equal(std, std2)
    with pytest.raises(ValueError, match=r"the run's reward takes \[T, 6\]"):
        loaded.reward_function()(input_features("goal-relative", obs))


def test_offline_rl_relabels_a_maze_dataset_with_a_goal_relative_reward(maze, maze_run):
    """The offline-RL reward loader takes the dataset's raw observations (6-d on Maze2D),
    not the model's 9 inputs — the relabelling IQL trains on."""
    from prefekf.offline_rl.learned_reward import load_reward
    from prefekf.offline_rl.relabel import learned_rewards

    res, path = maze_run
    reward = load_reward(path)
    assert reward.obs_dim == maze.obs_dim == 6
    obs = maze.observations[:300]
    mean, _ = res.reward_function()(obs)
    np.testing.assert_allclose(reward(obs)[0], mean, rtol=1e-6, atol=1e-6)
    relabelled = learned_rewards(reward, obs, where="--dataset maze")[1]
    assert relabelled.shape == (300,) and np.isfinite(relabelled).all()
