"""End to end: the synthetic task learns; the CLI writes a complete run directory; bad
input fails with a one-line message; a run directory loads back."""

import json
from pathlib import Path

import jax
import numpy as np
import pytest
from typer.testing import CliRunner

import prefekf
from prefekf.cli import app
from prefekf.datasets import make_synthetic
from prefekf.loop import build_method, prepare_task, run_loop

SOAR = Path(__file__).resolve().parents[2] / "shared" / "data" / "soar"


@pytest.mark.slow
def test_active_ekf_beats_warmup_and_random_on_synthetic():
    ds = make_synthetic(seed=0)
    final = {"infogain": [], "random": []}
    auc = {"infogain": [], "random": []}
    warm = []
    for seed in range(4):
        for acq in final:
            cfg = prefekf.RunConfig(dataset="synthetic", budget=60, segment_length=10, pool_size=3000, test_size=500,
                                    acquisition=acq, num_samples=32, seed=seed)
            task = prepare_task(cfg, ds)
            model, method = build_method(cfg, ds.obs_dim, task.max_len)
            ll = [r["test_loglik"] for r in run_loop(cfg, task, model, method).rows]
            final[acq].append(ll[-1])
            auc[acq].append(np.mean(ll))
            warm.append(ll[0])
    assert np.mean(final["infogain"]) > np.mean(warm) + 0.1
    assert np.mean(final["infogain"]) > np.mean(final["random"])
    assert np.mean(auc["infogain"]) > np.mean(auc["random"])


def _cli(args):
    return CliRunner().invoke(app, args, catch_exceptions=False)


SMALL = ["--dataset", "synthetic", "--segment-length", "10", "--pool-size", "500", "--test-size", "200",
         "--budget", "5", "--num-samples", "8", "--subspace-dim", "20", "--quiet"]


def test_cli_run_writes_run_directory_and_loads_back(tmp_path):
    out = tmp_path / "run"
    res = _cli(["run", *SMALL, "--out", str(out)])
    assert res.exit_code == 0, res.output
    for name in ("config.json", "metrics.json", "metrics.csv", "summary.json", "posterior.npz", "metrics.png"):
        assert (out / name).is_file(), name
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["budget"] == 5 and cfg["resolved"]["pool_size"] == 500 and cfg["method"] == "ekf"
    m = json.loads((out / "metrics.json").read_text())
    assert [r["step"] for r in m["rows"]] == list(range(6))
    for col in ("step", "test_loglik", "test_acc", "ece", "brier", "update_s", "acquire_s"):
        assert col in m["columns"] and col in (out / "metrics.csv").read_text().splitlines()[0].split(",")
    assert not list(tmp_path.glob(".run.partial-*"))  # atomic write leaves nothing behind
    # the saved posterior reproduces the run's final test predictions
    run = prefekf.load_run(out)
    task = prepare_task(run.config)
    from prefekf.predictive import build_pair_index, make_pair_prob_fn

    f = make_pair_prob_fn(run.model, build_pair_index(task.states, task.test, task.dataset.starts), beta=0.1)
    key = jax.random.split(jax.random.split(jax.random.PRNGKey(0))[1], 3 * 6).reshape(6, 3, -1)[5, 0]
    p = np.asarray(f(run.method.sample(key, run.state, run.method.num_samples))).mean(-1)
    assert prefekf.log_likelihood(p, task.test_y) == pytest.approx(m["rows"][-1]["test_loglik"], abs=1e-5)
    r = run.sample_rewards(jax.random.PRNGKey(1), task.dataset.observations[:7], 3)
    assert r.shape == (3, 7) and np.all(np.isfinite(r))
    assert run.config.test_split == "pairs"
    # a run directory written before test_split existed held out trajectories; loading says so
    cfg.pop("test_split")
    (out / "config.json").write_text(json.dumps(cfg))
    assert prefekf.load_run(out).config.test_split == "trajectories"


@pytest.mark.parametrize(
    "args, needle",
    [
        (["--dataset", "/nonexistent/file.hdf5"], "/nonexistent/file.hdf5"),
        (["--dataset", "no-such-task"], "no-such-task"),
        (["--budget", "100000"], "budget"),
        (["--pool-size", "100000000"], "pool_size"),
        (["--acquisition", "bogus"], "acquisition"),
        (["--method", "bogus"], "bogus"),
        (["--segment-length", "5000"], "segment_length"),
    ],
)
def test_cli_bad_input_one_line_error(tmp_path, args, needle):
    base = [a for a in SMALL]
    for flag in args[::2]:
        if flag in base:
            i = base.index(flag)
            del base[i : i + 2]
    res = _cli(["run", *base, *args, "--out", str(tmp_path / "r")])
    assert res.exit_code != 0
    text = res.output.strip()
    assert needle in text and "Traceback" not in text, text
    assert not (tmp_path / "r").exists()


def test_cli_bad_hdf5_names_file_and_field(tmp_path):
    import h5py

    path = tmp_path / "broken.hdf5"
    with h5py.File(path, "w") as f:
        f["observations"] = np.zeros((10, 3), np.float32)
        f["actions"] = np.zeros((10, 2), np.float32)
        f["rewards"] = np.zeros(9, np.float32)
        f["terminals"] = np.zeros(10, bool)
        f["timeouts"] = np.zeros(10, bool)
    res = _cli(["run", "--dataset", str(path), "--quiet", "--out", str(tmp_path / "r")])
    assert res.exit_code != 0
    assert "broken.hdf5" in res.output and "rewards" in res.output


def test_cli_datasets_lists_builtin():
    res = _cli(["datasets"])
    assert res.exit_code == 0
    for name in ("halfcheetah-mixed", "hopper-mixed", "walker2d-mixed", "synthetic"):
        assert name in res.output


SOAR_TASKS = {  # (folder, selection rule, bound on the final test log-likelihood; chance is −0.693)
    "drawer": ("scene_05_drawer/close_the_drawer", "argmax", -0.6),
    # Arg-max InfoGain on eggplant averages −0.61 over 5 seeds at the paper's sizes and B = 60
    # but is seed-dependent at these cut sizes (benchmarks/soar_active_bias.py); power
    # selection is above chance on every seed measured.
    "eggplant": ("scene_02_eggplant_wooden_bowl/put_the_purple_eggplant_in_the_brown_bowl", "power", -0.65),
}


@pytest.mark.skipif(not SOAR.is_dir(), reason="../shared/data/soar not present")
@pytest.mark.parametrize("name", sorted(SOAR_TASKS))
def test_soar_run_beats_chance(name):
    # Active EKF with the paper's held-out test pairs; sizes cut for test time.
    rel, selection, bound = SOAR_TASKS[name]
    cfg = prefekf.RunConfig(dataset=str(SOAR / rel), budget=20, num_samples=16, subspace_dim=50, test_size=1000,
                            selection=selection)
    res = prefekf.run(cfg)
    assert res.summary["task"]["mode"] == "success_failure"
    assert res.summary["task"]["test_split"] == "pairs"
    assert res.final["test_loglik"] > bound


BASELINE_FAST = {  # paper settings except the per-update steps and NUTS lengths, cut for CI time
    "ensemble": {"update_steps": 100},
    "dropout": {"update_steps": 100},
    "laplace": {"update_steps": 100},
    "llmcmc": {"update_steps": 100, "initial_warmup": 200, "initial_samples": 200, "update_samples": 100},
}


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(BASELINE_FAST))
def test_every_baseline_active_variant_learns_on_synthetic(name):
    """Active InfoGain with each baseline: the final test log-likelihood beats the warm-up
    value (averaged over two seeds)."""
    ds = make_synthetic(seed=0)
    warm, final = [], []
    for seed in range(2):
        cfg = prefekf.RunConfig(dataset="synthetic", method=name, budget=30, segment_length=10, pool_size=1000,
                                test_size=400, acquisition="infogain", num_samples=16 if name != "ensemble" else 5,
                                seed=seed, method_options=BASELINE_FAST[name])
        task = prepare_task(cfg, ds)
        model, method = build_method(cfg, ds.obs_dim, task.max_len)
        rows = run_loop(cfg, task, model, method).rows
        warm.append(rows[0]["test_loglik"])
        final.append(rows[-1]["test_loglik"])
        assert all(np.isfinite(r["test_loglik"]) and r["update_s"] >= 0 for r in rows)
    assert np.mean(final) > np.mean(warm) + 0.02, (warm, final)


@pytest.mark.parametrize(("name", "acq"), [("ensemble", "disagreement"), ("dropout", "entropy"), ("laplace", "random"),
                                           ("llmcmc", "disagreement")])
def test_baselines_run_through_the_public_api_with_other_acquisitions(name, acq):
    """Acquisition functions only see the [Q, M] probabilities, so one pairing per
    function and method covers the combinations (InfoGain: the test above)."""
    opts = {"update_steps": 5}
    if name == "llmcmc":
        opts.update(initial_warmup=20, initial_samples=20, update_warmup=5, update_samples=10)
    res = prefekf.run(prefekf.RunConfig(dataset="synthetic", method=name, acquisition=acq, budget=2, segment_length=10,
                                        pool_size=200, test_size=100, num_samples=5, method_options=opts))
    assert len(res.rows) == 3 and all(np.isfinite(r["test_loglik"]) for r in res.rows)
    assert len(set(res.summary["asked"])) == 2


def test_same_compute_sets_and_records_update_steps(tmp_path):
    out = tmp_path / "sc"
    res = _cli(["run", *SMALL, "--method", "ensemble", "--same-compute", "--out", str(out)])
    assert res.exit_code == 0, res.output
    cfg = json.loads((out / "config.json").read_text())
    sc = json.loads((out / "summary.json").read_text())["same_compute"]
    assert cfg["same_compute"] is True and cfg["method_options"]["update_steps"] == sc["update_steps"] >= 1
    assert sc["ekf_update_s"] > 0 and sc["step_s"] > 0
