"""The offline-RL pipeline end to end on a tiny generated HalfCheetah dataset: a reward
run → load_reward → prefekf label → prefekf offline-rl (gt, zero, run dir, relabelled
file; resume; refusals) → the offline-rl sweep (serial) → the report's offline-RL section."""

from __future__ import annotations

import csv
import json

import h5py
import jax
import numpy as np
import pytest

import prefekf
from prefekf.data.datasets import write_d4rl_hdf5
from prefekf.data.datasets.mujoco_generated import generate_mujoco
from prefekf.experiments.rundir import has_progress, run_kind, run_status
from prefekf.offline_rl import iql, read_file_attrs, reference_scores
from prefekf.offline_rl.relabel import learned_rewards
from prefekf.offline_rl.runner import OfflineRLConfig, run_offline_rl
from testkit import cli, one_line_error

#: Tiny IQL: 2 x 16 networks, 2 evaluations of 20 steps, 1 episode of <= 100 steps.
TINY = ["--steps", "40", "--eval-every", "20", "--eval-episodes", "1", "-o", "hidden=[16,16]", "-o", "batch_size=32"]
GEN = dict(search_iters=1, search_pop=4, search_horizon=30, max_episode_steps=100)




@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """A 1,500-step generated HalfCheetah file and a reward-learning run on it."""
    root = tmp_path_factory.mktemp("orl")
    path = generate_mujoco("halfcheetah-mixed", num_states=1500, cache_dir=root / "cache", **GEN)
    run_dir = root / "sweep" / "runs" / "tiny" / "ekf_infogain_seed0"
    cfg = prefekf.RunConfig(dataset=str(path), segment_length=10, pool_size=300, test_size=100, budget=3, num_samples=8,
                            subspace_dim=10)
    res = prefekf.run(cfg, run_dir)
    return {"root": root, "path": path, "run": run_dir, "result": res}


def test_every_run_reports_reward_quality_and_load_reward_gives_its_reward(world):
    q = world["result"].summary["reward_quality"]
    assert set(q) == {"epic", "reward_pearson", "segment_return_pearson", "segment_return_spearman"}
    assert all(isinstance(q[k], float) and -1.0 <= q[k] <= 1.0 for k in q), q
    assert 0.0 <= q["epic"] <= 1.0
    reward = prefekf.load_reward(world["run"])
    obs = h5py.File(world["path"], "r")["observations"][:200]
    mean, std = reward(obs)
    # reference: the same M posterior draws, every model on every state at once (vmap, no chunks)
    loaded = prefekf.load_run(world["run"])
    per_model = loaded.sample_rewards(jax.random.fold_in(jax.random.key(0), 0x5E7A), obs, reward.num_models)
    np.testing.assert_allclose(mean, per_model.mean(0), rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(std, per_model.std(0), rtol=1e-3, atol=1e-5)
    assert mean.shape == std.shape == (200,) and (std >= 0).all()


def test_label_writes_the_learned_reward_with_provenance(world, tmp_path):
    out = tmp_path / "relabelled.hdf5"
    res = cli(["label", world["run"], "--out", out])
    assert res.exit_code == 0, res.output
    with h5py.File(world["path"], "r") as src, h5py.File(out, "r") as f:
        for k in ("observations", "actions", "terminals", "timeouts", "next_observations", "infos/qpos", "infos/qvel"):
            np.testing.assert_array_equal(f[k][()], src[k][()], err_msg=k)
        r, raw = f["rewards"][()], f["infos/learned_reward_mean"][()]
    mean = prefekf.load_reward(world["run"]).mean(h5py.File(world["path"], "r")["observations"][()])
    np.testing.assert_allclose(raw, mean, rtol=1e-6)
    np.testing.assert_allclose(r, np.clip((mean - mean.mean()) / mean.std(), -10, 10), rtol=1e-4, atol=1e-4)
    attrs = read_file_attrs(out)
    assert attrs["method"] == "ekf" and attrs["acquisition"] == "infogain" and attrs["run_config"]["budget"] == 3
    refs = reference_scores(world["path"])
    assert attrs["env_id"] == "HalfCheetah-v5" and (attrs["ref_min_score"], attrs["ref_max_score"]) == (refs.r_random, refs.r_best)
    assert attrs["reward_transform"]["name"] == "zscore_clip" and attrs["reward_transform"]["clip"] == 10.0
    assert "git_commit" in attrs and attrs["date"][:2] == "20"
    one_line_error(cli(["label", world["run"], "--out", out]), "exists")  # never replaced silently


def test_relabelling_clips_outliers_and_refuses_other_observation_sizes(world):
    class Fake:
        obs_dim, run_dir = 2, "fake"

        def __call__(self, obs):
            m = np.zeros(obs.shape[0])
            m[0] = 1e6  # one extreme state: z ≈ sqrt(N), clipped to 10
            return m, np.zeros_like(m)

    r, mean, _, t = learned_rewards(Fake(), np.zeros((500, 2)), where="x")
    assert r[0] == 10.0 and np.all(r[1:] == r[1]) and t.floor == pytest.approx(r[1])
    with pytest.raises(ValueError, match="size 2.*size 3"):
        learned_rewards(Fake(), np.zeros((5, 3)), where="dataset x")


def test_offline_rl_end_to_end_gt_zero_learned_file(world, tmp_path):
    rel = tmp_path / "rel.hdf5"
    assert cli(["label", world["run"], "--out", rel]).exit_code == 0
    for reward in ("gt", "zero", world["run"], rel):
        out = tmp_path / f"orl-{len(list(tmp_path.iterdir()))}"
        res = cli(["offline-rl", "--dataset", world["path"], "--reward", reward, *TINY, "--out", out, "--quiet"])
        assert res.exit_code == 0, res.output
        with open(out / "metrics.csv") as f:
            rows = list(csv.DictReader(f))
        assert list(rows[0]) == ["step", "return_mean", "return_std", "normalized_score"]
        assert [int(r["step"]) for r in rows] == [20, 40] and all(np.isfinite(float(r["normalized_score"])) for r in rows)
        assert json.loads((out / "config.json").read_text())["reward"] == str(reward)
        pol = iql.load_policy(out / "policy.npz")
        assert pol.mlp[0][0].shape == (17, 16) and run_kind(out) == "offline-rl" and run_status(out) == "complete"
        s = json.loads((out / "summary.json").read_text())
        assert s["reward"]["source"] == {"gt": "gt", "zero": "zero"}.get(str(reward), "file" if reward == rel else "learned")
        if reward == "zero":
            assert s["reward_transform"]["std"] == 0.0 and s["reward_transform"]["floor"] == 0.0


def test_offline_rl_refuses_bad_input_in_one_line(world, tmp_path):
    base = ["offline-rl", "--dataset", world["path"], *TINY, "--quiet"]
    one_line_error(cli([*base, "--reward", "banana", "--out", tmp_path / "a"]), "unknown reward source")
    other = tmp_path / "other.hdf5"
    T = 50
    write_d4rl_hdf5(other, np.zeros((T, 3)), np.zeros((T, 2)), np.zeros(T), np.zeros(T, bool), np.eye(1, T, T - 1)[0] > 0,
                    metadata={"env_id": "HalfCheetah-v5"})
    one_line_error(cli(["offline-rl", "--dataset", other, "--reward", world["run"], *TINY, "--out", tmp_path / "b", "--quiet"]),
                   "size 17")
    one_line_error(cli(["label", world["run"], "--dataset", other, "--out", tmp_path / "c.hdf5"]), "size 3")
    no_actions = tmp_path / "noact.hdf5"
    with h5py.File(no_actions, "w") as f:
        f["observations"], f["rewards"], f["terminals"] = np.zeros((T, 17)), np.zeros(T), np.zeros(T, bool)
    one_line_error(cli([*base[:1], "--dataset", no_actions, "--reward", "gt", *TINY, "--out", tmp_path / "d", "--quiet"]),
                   "'actions'")
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("keep")
    one_line_error(cli([*base, "--reward", "gt", "--out", tmp_path / "mine"]), "not a prefekf run directory")
    assert (tmp_path / "mine" / "notes.txt").read_text() == "keep"


def test_a_killed_offline_rl_run_resumes_from_its_last_evaluation(world, tmp_path):
    cfg = OfflineRLConfig(dataset=str(world["path"]), reward="gt", steps=60, eval_every=20, eval_episodes=1,
                          iql={"hidden": [16, 16], "batch_size": 32})
    whole = run_offline_rl(cfg)

    def die(row):
        if row["step"] == 40:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_offline_rl(cfg, tmp_path / "run", on_eval=die)
    assert run_status(tmp_path / "run") == "failed"
    seen = []
    resumed = run_offline_rl(cfg, tmp_path / "run", resume=True, on_eval=lambda r: seen.append(r["step"]))
    assert seen == [60]  # only the last chunk was trained again
    assert [r["return_mean"] for r in resumed.rows] == pytest.approx([r["return_mean"] for r in whole.rows], rel=1e-5)
    for (w1, b1), (w2, b2) in zip(whole.policy.mlp, resumed.policy.mlp):
        np.testing.assert_allclose(w1, w2, rtol=1e-5, atol=1e-6)


def test_offline_rl_sweep_over_a_reward_sweep_then_report(world, tmp_path):
    from prefekf.experiments.report import make_report
    from prefekf.offline_rl.sweep import plan_offline_rl, run_offline_rl_sweep

    planned = plan_offline_rl(world["root"] / "sweep", steps=40, eval_every=20, eval_episodes=1,
                              iql={"hidden": [16, 16], "batch_size": 32})
    assert [p.settings["reward"] for p in planned] == ["gt", "zero", "learned"]
    assert planned == plan_offline_rl(world["root"] / "sweep", steps=40, eval_every=20, eval_episodes=1,
                                      iql={"hidden": [16, 16], "batch_size": 32})  # deterministic ids
    res = run_offline_rl_sweep(world["root"] / "sweep", tmp_path / "orl", planned=planned, backend="serial",
                               show_progress=False)
    assert res.counts["done"] == 3 and res.counts["failed"] == 0, res.failures
    text = make_report(tmp_path / "orl", n_resamples=200).read_text()
    assert "## Offline RL on learned rewards" in text and "| PreferenceEKF / infogain | 1 |" in text and "| GT | 1 |" in text
    assert (tmp_path / "orl" / "figures" / "offline_rl_curves.png").is_file()


@pytest.mark.slow  # three sweeps of three tiny IQL runs
def test_offline_rl_sweep_trains_runs_together_and_resumes_the_program(world, tmp_path, monkeypatch):
    from prefekf.experiments.report.offline_rl import load_offline_rl
    from prefekf.offline_rl import runner
    from prefekf.offline_rl.sweep import PlannedProgram, group_offline_rl, plan_offline_rl, run_offline_rl_sweep

    planned = plan_offline_rl(world["root"] / "sweep", steps=40, eval_every=20, eval_episodes=1,
                              iql={"hidden": [16, 16], "batch_size": 32})
    jobs = group_offline_rl(planned, tmp_path / "tog")
    assert len(jobs) == 1 and isinstance(jobs[0], PlannedProgram) and jobs[0].run_id.split("/")[1].startswith(".together-")
    sep = run_offline_rl_sweep(world["root"] / "sweep", tmp_path / "sep", planned=planned, backend="serial", show_progress=False)
    assert sep.counts["done"] == 3

    save = runner._ProgramCheckpoints.save

    def save_then_die(self, checkpoint):
        save(self, checkpoint)
        raise RuntimeError("killed after the first evaluation")

    monkeypatch.setattr(runner._ProgramCheckpoints, "save", save_then_die)
    first = run_offline_rl_sweep(world["root"] / "sweep", tmp_path / "tog", planned=planned, backend="serial",
                                 show_progress=False, together=True)
    assert first.counts["failed"] == 1 and "killed" in first.failures[0]["error"]
    assert has_progress(tmp_path / "tog" / "runs" / jobs[0].run_id)  # the program's checkpoint after its first evaluation
    assert not any(has_progress(tmp_path / "tog" / "runs" / p.run_id) for p in planned)  # the runs hold none of their own
    monkeypatch.setattr(runner._ProgramCheckpoints, "save", save)
    again = run_offline_rl_sweep(world["root"] / "sweep", tmp_path / "tog", planned=planned, backend="serial",
                                 show_progress=False, together=True)
    assert again.counts["done"] == 1 and again.counts["failed"] == 0, again.failures
    for p in planned:
        a, b = tmp_path / "sep" / "runs" / p.run_id, tmp_path / "tog" / "runs" / p.run_id
        assert run_status(b) == "complete" and json.loads((b / "summary.json").read_text())["trained_together"]["runs"] == 3
        assert [r["step"] for r in json.loads((b / "metrics.json").read_text())["rows"]] == [20, 40]
        for (w1, b1), (w2, b2) in zip(iql.load_policy(a / "policy.npz").mlp, iql.load_policy(b / "policy.npz").mlp):
            np.testing.assert_allclose(w1, w2, rtol=1e-4, atol=1e-5)  # vmapped program vs separate runs: float rounding
    assert len(load_offline_rl(tmp_path / "tog")) == 3  # the program's own directory is not a run of the report
