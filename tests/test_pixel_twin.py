"""A built-in pixel task end to end without rendering: a tiny stand-in written where the
cache keeps ``halfcheetah-mixed-pixels`` (synthetic frames and a state twin,
``pixel_kit.write_fake_pixel_task``), then ``prefekf sweep --preset pixels`` (EKF and
dropout × InfoGain and random, one seed, a tiny encoder) and ``prefekf report`` on it,
``prefekf label`` of the state twin with a run's frame rewards, and the offline-RL reward
source of a pixel run (docs/pixels.md, "Using a pixel run")."""

from __future__ import annotations

import csv
import json
import math

import h5py
import numpy as np
import pytest
from pixel_kit import write_fake_pixel_task
from testkit import cli

TASK = "halfcheetah-mixed-pixels"
TINY_FLAGS = ["--encoder-channels", "4,8,8", "--embed-dim", "16", "--frame-stack", "2", "--pretrain-steps", "0",
              "--finetune-steps", "10", "--hidden", "16,16", "--budget", "2", "--pool-size", "150", "--test-size", "60",
              "--warmup", "12", "--segment-length", "5", "--num-samples", "8", "--subspace-dim", "20",
              "--option", "update_steps=5", "warmup_steps=20"]


@pytest.fixture(scope="module")
def twin_cache(tmp_path_factory):
    """A dataset cache holding only the stand-in pixel task (the environment points at it
    for this module's tests)."""
    cache = tmp_path_factory.mktemp("twin-cache")
    write_fake_pixel_task(cache, TASK, n_traj=12, length=40, size=32)
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("PREFEKF_CACHE_DIR", str(cache))
        mp.setenv("MPLBACKEND", "Agg")
        yield cache


@pytest.fixture(scope="module")
def pixel_sweep(twin_cache, tmp_path_factory):
    out = tmp_path_factory.mktemp("pixel-sweep") / "res"
    res = cli(["sweep", "--preset", "pixels", "--tasks", TASK, "--seeds", "0", "--methods", "ekf", "dropout", *TINY_FLAGS,
               "--backend", "serial", "--quiet", "--out", out])
    assert res.exit_code == 0, res.output
    runs = {(r["settings"]["method"], r["settings"]["acquisition"]): out / "runs" / r["run_id"]
            for r in json.loads((out / "sweep.json").read_text())["runs"]}
    return out, runs


def test_the_stand_in_loads_by_name_as_a_pixel_task_with_its_state_twin(twin_cache):
    from prefekf.data.datasets import builtin_cached, is_image_source, load_dataset
    from prefekf.data.datasets.images import ImageDataset

    assert builtin_cached(TASK) is True and is_image_source(TASK)
    ds = load_dataset(TASK)
    assert isinstance(ds, ImageDataset) and ds.has_state and ds.observations.shape == (480, 2)
    assert ds.frame_shape == (32, 32, 3) and ds.num_trajectories == 12


@pytest.mark.slow
def test_pixels_preset_sweep_and_report_handle_image_runs(pixel_sweep):
    out, runs = pixel_sweep
    sweep = json.loads((out / "sweep.json").read_text())
    assert sweep["name"] == "pixels" and sweep["counts"]["done"] == 4 and sweep["counts"]["failed"] == 0
    assert set(runs) == {(m, a) for m in ("ekf", "dropout") for a in ("infogain", "random")}
    for d in runs.values():
        cfg = json.loads((d / "config.json").read_text())
        assert cfg["resolved"]["image"]["model"] == "conv" and (d / "encoder.npz").is_file()
    res = cli(["report", out, "--n-resamples", "200"])
    assert res.exit_code == 0, res.output
    report = (out / "report.md").read_text()
    assert "4 complete runs" in report and f"`{TASK}`" in report and "pixels" in report
    with open(out / "tables" / "per_task_final.csv") as f:
        rows = [r for r in csv.DictReader(f) if r["task"] == TASK]
    assert {(r["method"], r["acquisition"]) for r in rows} == set(runs)
    for r in rows:
        for col in ("final_test_loglik_mean", "auc_mean", "warmup_test_loglik_mean", "final_test_acc_mean"):
            assert math.isfinite(float(r[col])), (r["group"], col)
        assert -5.0 < float(r["final_test_loglik_mean"]) < 0.0


@pytest.mark.slow
def test_label_relabels_the_state_twin_with_each_steps_frame_stack_reward(pixel_sweep, tmp_path):
    from prefekf.data.datasets import load_dataset
    from prefekf.offline_rl.learned_reward import load_reward
    from prefekf.offline_rl.reward_transform import transform_rewards

    _, runs = pixel_sweep
    run = runs[("ekf", "infogain")]
    res = cli(["label", run, "--out", tmp_path / "relabelled.hdf5"])
    assert res.exit_code == 0, res.output
    ds = load_dataset(TASK)
    want, _ = load_reward(run)(ds.frames.read(np.arange(ds.num_states)), ds.starts)  # per-frame rewards, per trajectory
    with h5py.File(tmp_path / "relabelled.hdf5", "r") as f:
        assert "infos/pixels" not in f  # the state twin, not the frames
        np.testing.assert_array_equal(f["observations"][()], ds.observations)
        np.testing.assert_allclose(f["infos/learned_reward_mean"][()], want, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(f["rewards"][()], transform_rewards(want)[0], rtol=1e-5, atol=1e-5)


@pytest.mark.slow
def test_offline_rl_reward_source_of_a_pixel_run(pixel_sweep):
    from prefekf.offline_rl.relabel import resolve_dataset
    from prefekf.offline_rl.runner import load_reward_source
    from prefekf.offline_rl.transitions import load_transitions

    _, runs = pixel_sweep
    path = resolve_dataset(TASK)
    tr = load_transitions(path)
    for key in (("ekf", "random"), ("dropout", "infogain")):
        raw, source = load_reward_source(str(runs[key]), tr, dataset=TASK, path=path)
        assert raw.shape == (tr.size,) and np.all(np.isfinite(raw)) and np.std(raw) > 0
        assert source["source"] == "learned" and source["method"] == key[0] and source["run_dataset"] == TASK
