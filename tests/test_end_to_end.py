"""End to end: PreferenceEKF and every baseline learn on the synthetic task, active beats
random, the SOAR tasks end above chance, same-compute mode records its step count."""

import json

import numpy as np
import pytest
import prefekf
from testkit import SOAR_TASKS as SOAR_DIRS, needs_soar
from prefekf import build_method, prepare_task, run_loop
from prefekf.data.datasets import make_synthetic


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


SOAR_TASKS = {  # (selection rule, method options, bound on the final test log-likelihood; chance is −0.693)
    "drawer": ("argmax", {}, -0.6),
    # Arg-max InfoGain on eggplant averages −0.61 over 5 seeds at the paper's sizes and B = 60
    # but is seed-dependent at these cut sizes (benchmarks/soar_active_bias.py); power
    # selection is above chance on every seed measured. With the issue-9 defaults (the
    # paper's V, SGD lr 3e-3) eggplant at these cut sizes is below chance (final −1.136,
    # −0.989, −0.728 on seeds 0–2; −0.540, −0.618, −0.644 with the settings below, the
    # defaults before issue 9): stronger updates overfit its ambiguous labels (BENCHMARKS.md,
    # "EKF fidelity (issue 9): tuning"). Pinned to those settings until that is solved.
    "eggplant": ("power", {"obs_var": 0.14, "sgd": {"learning_rate": 1e-4}}, -0.65),
}


@pytest.mark.slow
@needs_soar
@pytest.mark.parametrize("name", sorted(SOAR_TASKS))
def test_soar_run_beats_chance(name):
    # Active EKF with the paper's held-out test pairs; sizes cut for test time.
    selection, options, bound = SOAR_TASKS[name]
    cfg = prefekf.RunConfig(dataset=str(SOAR_DIRS[name]), budget=20, num_samples=16, test_size=1000,
                            selection=selection, method_options={**options, "subspace_dim": 50})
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
                                           pytest.param("llmcmc", "disagreement", marks=pytest.mark.slow)])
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
    cfg = prefekf.RunConfig(dataset="synthetic", method="ensemble", same_compute=True, budget=2, segment_length=10,
                            pool_size=300, test_size=100)
    res = prefekf.run(cfg, out)
    recorded = json.loads((out / "config.json").read_text())
    sc = res.summary["same_compute"]
    assert recorded["method"]["same_compute"] is True and recorded["method"]["options"]["update_steps"] == sc["update_steps"] >= 1
    assert sc["ekf_update_s"] > 0 and sc["step_s"] > 0
