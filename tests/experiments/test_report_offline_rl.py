"""The report's offline-RL section on hand-made offline-RL run directories: moving
averages, the table against GT and Zero, tests and rliable's IQM against hand-computed
values (scipy's trimmed mean as the independent reference)."""

from __future__ import annotations

import csv

import numpy as np
import pytest
from scipy.stats import trim_mean

from prefekf.experiments.report import make_report
from prefekf.experiments.report.aggregate import Estimator
from prefekf.experiments.report.offline_rl import WINDOW, final_scores, load_offline_rl, rliable_aggregates
from prefekf.experiments.rundir import RunWriter, iter_run_dirs

STEPS = [10, 20, 30, 40, 50, 60]


def _write(root, task, reward, seed, scores):
    d = root / "runs" / task / f"{reward}_seed{seed}"
    rows = [{"step": s, "return_mean": 10.0 * v, "return_std": 1.0, "normalized_score": v} for s, v in zip(STEPS, scores)]
    src = {"gt": {"source": "gt"}, "zero": {"source": "zero"}}.get(reward, {"source": "learned", "method": "ekf",
                                                                           "acquisition": "infogain"})
    with RunWriter.open(d, kind="offline-rl") as w:
        w.complete(config={"dataset": task, "reward": reward, "seed": seed}, rows=rows, columns=list(rows[0]),
                   summary={"reward": src}, posterior=None, arrays={"policy.npz": {"W0": np.zeros(2)}},
                   csv_columns=list(rows[0]))


@pytest.fixture
def results(tmp_path):
    rng = np.random.default_rng(0)
    table = {}
    for task, shift in (("task-a", 0.0), ("task-b", 5.0)):
        for seed in range(3):
            for reward, level in (("gt", 100.0), ("zero", 20.0), ("learned", 60.0)):
                scores = level + shift + rng.normal(0, 3, len(STEPS))
                table[(task, reward, seed)] = scores
                _write(tmp_path, task, reward, seed, scores)
    return tmp_path, table


def test_final_scores_are_the_moving_average_of_the_last_evaluations(results):
    root, table = results
    recs = load_offline_rl(root)
    assert len(recs) == 18 and not list(iter_run_dirs(root))  # offline-RL dirs are not reward-learning runs
    rows = {(r["task"], r["group"]): r for r in final_scores(recs, Estimator(500))}
    for task in ("task-a", "task-b"):
        ma = {rew: np.mean([table[(task, rew, s)][-WINDOW:].mean() for s in range(3)]) for rew in ("gt", "zero", "learned")}
        learned = rows[(task, "PreferenceEKF / infogain")]
        assert rows[(task, "GT")]["final_mean"] == pytest.approx(ma["gt"])
        assert learned["final_mean"] == pytest.approx(ma["learned"])
        assert learned["minus_gt"] == pytest.approx(ma["learned"] - ma["gt"])
        assert learned["gap_recovered"] == pytest.approx((ma["learned"] - ma["zero"]) / (ma["gt"] - ma["zero"]))
        assert learned["ci_low"] <= learned["final_mean"] <= learned["ci_high"] and learned["n"] == 3


def test_rliable_iqm_matches_a_trimmed_mean(results):
    root, table = results
    rows, profiles = rliable_aggregates(load_offline_rl(root), 300)
    by = {r["group"]: r for r in rows}
    for rew, group in (("gt", "GT"), ("zero", "Zero"), ("learned", "PreferenceEKF / infogain")):
        finals = [table[(t, rew, s)][-WINDOW:].mean() / 100 for t in ("task-a", "task-b") for s in range(3)]
        assert by[group]["iqm"] == pytest.approx(trim_mean(finals, 0.25))
        assert by[group]["mean"] == pytest.approx(np.mean(finals))
        assert by[group]["iqm_low"] <= by[group]["iqm"] <= by[group]["iqm_high"]
        frac = np.asarray(profiles[group]["fraction"])
        assert np.all(np.diff(frac) <= 1e-12) and frac[0] == 1.0  # a profile only falls, from every run above min τ


def test_report_section_tables_tests_and_figures(results):
    root, _ = results
    text = make_report(root, n_resamples=300).read_text()
    assert text.startswith("# prefekf offline-RL report") and "## Offline RL on learned rewards" in text
    assert "PreferenceEKF / infogain > Zero" in text and "GT > PreferenceEKF / infogain" in text
    for f in ("figures/offline_rl_curves.png", "figures/offline_rl_rliable.png", "tables/offline_rl_final.csv"):
        assert (root / f).is_file(), f
    with open(root / "tables" / "offline_rl_tests.csv") as f:
        tests = list(csv.DictReader(f))
    gt_zero = [t for t in tests if t["group_a"] == "GT" and t["group_b"] == "Zero"]
    assert len(gt_zero) == 2 and all(float(t["p_value"]) < 0.05 for t in gt_zero)  # 100 vs 20, sd 3
