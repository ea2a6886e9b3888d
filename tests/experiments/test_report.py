"""The report on synthetic run records (no run, no Ray): statistics against hand-computed
values, n from finite values only, mixed settings that do not sort, small-n notes, and
one-line refusals of damaged files."""

from __future__ import annotations

import csv
import json
import math

import numpy as np
import pytest

import prefekf
from prefekf.experiments.report import make_report
from prefekf.experiments.rundir import RunDirError, RunWriter


def fake_run(path, *, method="ekf", acquisition="infogain", seed=0, curve=(-0.69, -0.5, -0.4), total_s=10.0, dataset="synthetic",
             **settings):
    """A complete run directory with the given test log-likelihood curve."""
    cfg = prefekf.RunConfig(dataset=dataset, method=method, acquisition=acquisition, seed=seed, budget=len(curve) - 1,
                            **settings)
    rows = [{"step": t, "num_labels": 8 + t, "test_loglik": v, "test_acc": 0.5, "ece": 0.1, "brier": 0.25, "update_s": 0.01,
             "acquire_s": 0.1, "eval_s": 0.01} for t, v in enumerate(curve)]
    summary = {"timing": {"total_s": total_s, "total_update_s": 1.0, "total_acquire_s": 2.0}, "environment": {"date": "2026-12-15"},
               "reliability": {"edges": [0.0, 0.5, 1.0], "count": [3, 1], "mean_pred": [0.25, 0.75], "freq": [0.0, 1.0]},
               "num_params": 100}
    with RunWriter.open(path, budget=cfg.budget) as w:
        w.complete(config={**cfg.to_dict(), "resolved": {"num_samples": 8}}, rows=rows, columns=list(rows[0]), summary=summary,
                   posterior={})
    return path


def read_csv(path):
    with open(path) as f:
        return list(csv.DictReader(f))


def test_final_metrics_tests_and_runtime_match_hand_computed_values(tmp_path):
    a = [(-0.69, -0.5, -0.40), (-0.69, -0.45, -0.30), (-0.69, -0.55, -0.35)]
    r = [(-0.69, -0.6, -0.55), (-0.69, -0.65, -0.60), (-0.69, -0.62, -0.50)]
    for s, (ca, cr) in enumerate(zip(a, r)):
        fake_run(tmp_path / f"a{s}", seed=s, curve=ca, total_s=10.0 + s)
        fake_run(tmp_path / f"r{s}", seed=s, acquisition="random", curve=cr, total_s=5.0)
    make_report(tmp_path, n_resamples=2000)
    final = {row["acquisition"]: row for row in read_csv(tmp_path / "tables" / "final_metrics.csv")}
    assert float(final["infogain"]["final_test_loglik_mean"]) == pytest.approx(np.mean([c[-1] for c in a]), abs=1e-5)
    # normalised AUC = trapezoid area / B: for (-0.69, -0.5, -0.4): ((-0.69-0.5)/2 + (-0.5-0.4)/2) / 2
    auc = np.mean([((c[0] + c[1]) / 2 + (c[1] + c[2]) / 2) / 2 for c in a])
    assert float(final["infogain"]["auc_mean"]) == pytest.approx(auc, abs=1e-5)
    stats = {(row["test"], row["metric"]): row for row in read_csv(tmp_path / "tables" / "stats.csv")}
    t = stats[("PreferenceEKF (A vs. R, infogain)", "final log-lik")]
    assert float(t["mean_diff"]) == pytest.approx(np.mean([c[-1] for c in a]) - np.mean([c[-1] for c in r]), abs=1e-5)
    assert int(t["n_a"]) == int(t["n_b"]) == 3 and t["small_n"] == "True"
    runtime = {row["acquisition"]: row for row in read_csv(tmp_path / "tables" / "runtime.csv")}
    assert float(runtime["infogain"]["total_s_mean"]) == pytest.approx(11.0)
    assert float(runtime["random"]["ratio_to_ekf"]) == pytest.approx(1.0)  # relative to EKF with the same acquisition
    text = (tmp_path / "report.md").read_text()
    assert "indicative (small n)" in text and "share the warm-up" in text
    assert "scaling_m.png" in text and not (tmp_path / "figures" / "scaling_m.png").exists()


def test_per_task_tables_and_ekf_against_the_best_baseline_per_task(tmp_path):
    # final values per (task, method, acquisition), two seeds each; step 0 = warm-up
    finals = {("synthetic", "ekf"): (-0.30, -0.34), ("synthetic", "dropout"): (-0.40, -0.38), ("synthetic", "ensemble"): (-0.50, -0.60),
              ("halfcheetah-mixed", "ekf"): (-0.50, -0.52), ("halfcheetah-mixed", "dropout"): (-0.45, -0.41),
              ("halfcheetah-mixed", "ensemble"): (-0.48, -0.46)}
    for (task, method), vals in finals.items():
        for seed, v in enumerate(vals):
            for acq, shift in (("infogain", 0.0), ("random", -0.05)):
                fake_run(tmp_path / f"{task}-{method}-{acq}-{seed}", dataset=task, method=method, acquisition=acq, seed=seed,
                         curve=(-0.6 - 0.01 * seed, -0.55, v + shift))
    make_report(tmp_path, n_resamples=500)
    rows = {(x["task"], x["method"], x["acquisition"]): x for x in read_csv(tmp_path / "tables" / "per_task_final.csv")}
    assert len(rows) == 12
    for (task, method), vals in finals.items():
        got = rows[(task, method, "infogain")]
        assert float(got["final_test_loglik_mean"]) == pytest.approx(np.mean(vals), abs=1e-6)
        assert float(rows[(task, method, "random")]["final_test_loglik_mean"]) == pytest.approx(np.mean(vals) - 0.05, abs=1e-6)
        assert float(got["warmup_test_loglik_mean"]) == pytest.approx(-0.605, abs=1e-6) and got["runs"] == "2"
    best = {x["task"]: x for x in read_csv(tmp_path / "tables" / "ekf_vs_best_baseline.csv")}
    assert best["synthetic"]["best_baseline"] == "dropout" and float(best["synthetic"]["margin"]) == pytest.approx(-0.32 + 0.39, abs=1e-6)
    assert best["halfcheetah-mixed"]["best_baseline"] == "dropout"
    assert float(best["halfcheetah-mixed"]["margin"]) == pytest.approx(-0.51 + 0.43, abs=1e-6)
    text = (tmp_path / "report.md").read_text()
    assert "| synthetic | -0.320 / -0.370 | -0.550 / -0.600 | -0.390 / -0.440 |" in text  # EKF, DeepEnsemble, Dropout columns
    assert "| halfcheetah-mixed | infogain | -0.510 | Dropout | -0.430 | -0.080 |" in text


def test_n_counts_finite_values_only(tmp_path):
    fake_run(tmp_path / "a", seed=0, curve=(-0.69, -0.5, -0.4))
    fake_run(tmp_path / "b", seed=1, curve=(-0.69, -0.5, float("nan")))  # saved as null
    make_report(tmp_path, n_resamples=500)
    (row,) = read_csv(tmp_path / "tables" / "final_metrics.csv")
    assert row["final_test_loglik_n"] == "1" and float(row["final_test_loglik_mean"]) == pytest.approx(-0.4)
    assert float(row["final_test_loglik_ci_low"]) == float(row["final_test_loglik_ci_high"]) == pytest.approx(-0.4)
    assert "1 of 2" in (tmp_path / "report.md").read_text()
    curves = read_csv(tmp_path / "figures" / "loglik_curves.csv")
    assert [int(c["n"]) for c in curves] == [2, 2, 1]


def test_runs_with_differing_defaults_and_explicit_sizes_group_and_sort(tmp_path):
    fake_run(tmp_path / "a", pool_size=500)
    fake_run(tmp_path / "b")                  # pool_size None (the default) beside an explicit 500
    fake_run(tmp_path / "c", pool_size=1000, hidden=(32, 32))
    path = make_report(tmp_path, n_resamples=200)
    groups = {row["group"] for row in read_csv(tmp_path / "tables" / "final_metrics.csv")}
    assert len(groups) == 3 and any("pool_size=None" in g for g in groups)
    assert path.is_file()


def test_damaged_run_files_are_refused_in_one_line(tmp_path):
    d = fake_run(tmp_path / "a")
    (d / "metrics.json").write_text("[]")
    with pytest.raises(RunDirError, match=r"metrics.json: expected a JSON dict"):
        make_report(tmp_path)
    d = fake_run(tmp_path / "b")
    (tmp_path / "a").rename(tmp_path / ".a")  # hidden folders are not runs
    cfg = json.loads((d / "config.json").read_text())
    cfg["budget"] = [1, 2]
    (d / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(RunDirError, match=r"config.json: budget=\[1, 2\]: must be an integer"):
        make_report(tmp_path)
    empty = tmp_path / "nothing-here"
    empty.mkdir()
    with pytest.raises(RunDirError, match="no complete run"):
        make_report(empty)


def test_legacy_flat_run_directories_are_read(tmp_path):
    d = fake_run(tmp_path / "a")
    (d / "prefekf-run.json").unlink()  # format version 1: no marker, every legacy file present
    (d / "posterior.npz").write_bytes(b"")
    (d / "metrics.png").write_bytes(b"")
    flat = {"dataset": "synthetic", "method": "ekf", "acquisition": "infogain", "budget": 2, "subspace_dim": 200,
            "subspace": "svd", "hidden": [64, 64], "seed": 0, "method_options": {}}
    (d / "config.json").write_text(json.dumps(flat))
    make_report(tmp_path, n_resamples=100)
    (row,) = read_csv(tmp_path / "tables" / "final_metrics.csv")
    assert math.isclose(float(row["final_test_loglik_mean"]), -0.4, abs_tol=1e-6)


def test_an_unwritable_results_folder_is_one_line(tmp_path, monkeypatch):
    import errno
    import pathlib

    fake_run(tmp_path / "a")

    def denied(self, *a, **k):
        raise PermissionError(errno.EACCES, "Permission denied", str(self))

    monkeypatch.setattr(pathlib.Path, "mkdir", denied)
    with pytest.raises(RunDirError, match="permission denied"):
        make_report(tmp_path)


def test_per_task_tables_show_the_settings_that_vary(tmp_path):
    """Runs with different --pool-size (a setting shared by the methods) and an EKF-only
    option: the pool size is a column, the option splits the EKF's column, no row is empty."""
    for pool, shift in ((500, 0.0), (1000, 0.1)):
        for seed in (0, 1):
            fake_run(tmp_path / f"ekf-{pool}-{seed}", seed=seed, pool_size=pool, curve=(-0.6, -0.5, -0.30 + shift))
            fake_run(tmp_path / f"drop-{pool}-{seed}", method="dropout", seed=seed, pool_size=pool, curve=(-0.6, -0.5, -0.40 + shift))
    make_report(tmp_path, n_resamples=200)
    text = (tmp_path / "report.md").read_text()
    assert "| task | pool_size | PreferenceEKF | Dropout |" in text
    assert "| synthetic | 500 | -0.300 | -0.400 |" in text and "| synthetic | 1000 | -0.200 | -0.300 |" in text
    assert "| task | pool_size | acquisition | PreferenceEKF | best baseline | its final | margin |" in text
    assert "| synthetic | 1000 | infogain | -0.200 | Dropout | -0.300 | +0.100 |" in text
    best = read_csv(tmp_path / "tables" / "ekf_vs_best_baseline.csv")
    assert sorted(x["settings"] for x in best) == ["pool_size=1000", "pool_size=500"] and "factors" not in best[0]
    fake_run(tmp_path / "ekf-d50", pool_size=500, subspace_dim=50, curve=(-0.6, -0.5, -0.25))
    make_report(tmp_path, n_resamples=200)
    text = (tmp_path / "report.md").read_text()
    assert "| task | pool_size | PreferenceEKF | PreferenceEKF · subspace_dim=50 | Dropout |" in text
    assert "| synthetic | 500 | -0.300 | -0.250 | -0.400 |" in text and "| synthetic | 1000 | -0.200 | – | -0.300 |" in text


def test_a_folder_filled_by_several_sweep_invocations_says_so(tmp_path):
    """The configuration table is the last invocation's plan; with earlier invocations in
    sweep.json's history the report says the folder holds the runs of all of them and lists
    each invocation (a folder filled with ``--methods ekf`` then ``--methods ensemble``)."""
    fake_run(tmp_path / "a0", seed=0)
    fake_run(tmp_path / "d0", seed=0, method="dropout")
    first = {"name": "demo", "grid": "1 task(s) x 1 seed(s) x methods ekf", "started": "2026-12-25T02:14:14+0000",
             "finished": "2026-12-25T02:19:15+0000", "status": "finished",
             "counts": {"planned": 1, "done": 1, "skipped": 0, "failed": 0, "resumed": 0}}
    last = {**first, "grid": "1 task(s) x 1 seed(s) x methods dropout", "started": "2026-12-25T05:12:19+0000",
            "finished": "2026-12-25T06:05:13+0000", "spec": {"tasks": ["synthetic"], "seeds": [0], "methods": ["dropout"]},
            "history": [first]}
    (tmp_path / "sweep.json").write_text(json.dumps(last))
    make_report(tmp_path, n_resamples=200)
    text = (tmp_path / "report.md").read_text()
    assert "filled by 2 invocations" in text
    assert "| 1 | 1 task(s) x 1 seed(s) x methods ekf | 2026-12-25T02:14:14+0000" in text
    assert "| 2 | 1 task(s) x 1 seed(s) x methods dropout | 2026-12-25T05:12:19+0000" in text
    # without a history: no such note
    (tmp_path / "sweep.json").write_text(json.dumps({k: v for k, v in last.items() if k != "history"}))
    make_report(tmp_path, n_resamples=200)
    assert "invocations" not in (tmp_path / "report.md").read_text()
