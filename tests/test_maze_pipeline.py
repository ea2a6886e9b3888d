"""Everything downstream works on the Maze2D tasks unchanged: reward quality (EPIC against
the goal reward of the observation), every method and acquisition, the main sweep preset,
offline RL's evaluation environment and reference scores."""

from __future__ import annotations

import json

import jax
import numpy as np
import pytest

pytest.importorskip("gymnasium_robotics")

import prefekf  # noqa: E402
from prefekf.data.datasets import load_dataset  # noqa: E402
from prefekf.data.datasets.maze_generated import generate_maze  # noqa: E402
from prefekf.data.datasets.maze_layout import goal_distance, goal_rewards  # noqa: E402
from prefekf.experiments.reward_quality import true_reward_epic  # noqa: E402

#: A tiny run on a tiny maze (seconds after compilation).
TINY = dict(segment_length=20, pool_size=300, test_size=100, budget=2, warmup=3, num_samples=8)
FAST_OPTIONS = {"ensemble": {"update_steps": 5}, "dropout": {"update_steps": 5}, "laplace": {"update_steps": 5},
                "llmcmc": {"update_steps": 5, "initial_warmup": 20, "initial_samples": 20, "update_warmup": 5,
                           "update_samples": 10}, "ekf": {"subspace_dim": 10}}


@pytest.fixture(scope="module")
def maze_file(tmp_path_factory):
    return generate_maze("maze2d-umaze", num_states=1500, cache_dir=tmp_path_factory.mktemp("cache"))


def test_epic_is_against_the_goal_reward_of_the_observation(maze_file):
    ds = load_dataset(maze_file)
    key = jax.random.key(0)
    same = true_reward_epic(key, lambda o: goal_rewards(o, "sparse"), ds)
    shifted = true_reward_epic(key, lambda o: 3.0 * goal_rewards(o, "sparse") - 1.0, ds)  # EPIC ignores scale and shift
    dense = true_reward_epic(key, lambda o: np.exp(-goal_distance(o)), ds)
    opposite = true_reward_epic(key, lambda o: -goal_rewards(o, "sparse"), ds)
    assert same == pytest.approx(0.0, abs=1e-6) and shifted == pytest.approx(0.0, abs=1e-6)
    assert 0.05 < dense < 0.6 and opposite == pytest.approx(1.0, abs=1e-6)


def test_the_main_preset_holds_the_mazes_next_to_locomotion():
    from prefekf.experiments.sweeps.presets import preset

    tasks = preset("main").tasks
    assert tasks[:3] == ("halfcheetah-mixed", "hopper-mixed", "walker2d-mixed")
    assert {"maze2d-umaze", "maze2d-medium", "maze2d-large"} <= set(tasks)
    assert set(preset("calibration").tasks) == set(tasks)  # the calibration report reuses the main grid
    assert "maze2d-umaze" not in preset("acquisition").tasks


def test_evaluation_environment_and_reference_scores(maze_file):
    from prefekf.offline_rl.reference_scores import reference_scores, sidecar_path
    from prefekf.offline_rl.rollouts import evaluate_policy

    md = load_dataset(maze_file).metadata
    res = evaluate_policy(md["env_id"], lambda o: np.zeros((o.shape[0], 2), np.float32), 2, max_episode_steps=40)
    assert res.lengths.tolist() == [40, 40] and np.all(res.returns >= 0)
    refs = reference_scores(maze_file, num_episodes=3)
    side = json.loads(sidecar_path(maze_file).read_text())
    assert side["kind"] == "maze2d" and side["maze"] == "umaze" and side["max_episode_steps"] == 300
    assert refs.r_best > refs.r_random and refs.r_best == pytest.approx(np.mean(side["best_returns"]))
    assert reference_scores(maze_file, num_episodes=3, compute=False) == refs  # read back from the side file


def test_maze_references_default_to_100_episodes(maze_file, tmp_path, monkeypatch):
    import shutil

    from prefekf.data.datasets import maze_env
    from prefekf.offline_rl.reference_scores import reference_scores

    seen = []

    def fake(maze, reward, reset_seeds, *, seed, max_episode_steps):
        seen.append((maze, reward, len(reset_seeds), max_episode_steps))
        return {"random_returns": [0.0] * len(reset_seeds), "best_returns": [200.0] * len(reset_seeds)}

    monkeypatch.setattr(maze_env, "reference_returns", fake)
    copy = shutil.copy(maze_file, tmp_path / "copy.hdf5")
    assert reference_scores(copy)[:2] == (0.0, 200.0) and seen == [("umaze", "sparse", 100, 300)]


@pytest.mark.slow
@pytest.mark.parametrize(("method", "acquisition"), [(m, "infogain") for m in sorted(FAST_OPTIONS)]
                         + [("ekf", a) for a in ("disagreement", "entropy", "epig", "random")])
def test_every_method_and_acquisition_runs_on_a_maze(maze_file, method, acquisition):
    cfg = prefekf.RunConfig(dataset=str(maze_file), method=method, acquisition=acquisition, seed=0,
                            method_options=FAST_OPTIONS[method], **{**TINY, "num_samples": 5 if method == "ensemble" else 8})
    res = prefekf.run(cfg)
    assert len(res.rows) == 3 and all(np.isfinite(r["test_loglik"]) for r in res.rows)
    rq = res.summary["reward_quality"]
    assert rq["epic"] is not None and 0.0 <= rq["epic"] <= 1.0


@pytest.mark.slow
def test_offline_rl_on_a_maze_scores_against_its_references(maze_file, tmp_path):
    from prefekf.offline_rl.runner import OfflineRLConfig, run_offline_rl

    res = run_offline_rl(OfflineRLConfig(dataset=str(maze_file), reward="gt", steps=200, eval_every=100, eval_episodes=2),
                         tmp_path / "orl")
    summary = json.loads((tmp_path / "orl" / "summary.json").read_text())
    assert summary["dataset"]["env_id"].endswith("prefekf/maze2d-umaze-v0") and summary["dataset"]["max_episode_steps"] == 300
    assert summary["reference_scores"]["r_best"] > summary["reference_scores"]["r_random"]
    assert all(r["normalized_score"] is not None for r in res.rows)
