"""The report's offline-RL section: IQL on learned rewards against the GT and Zero
references, from the offline-RL run directories under RESULTS_DIR.

Per run, the score at each evaluation is the normalised score (100 = the generator's
best controller, 0 = uniform random actions; the undiscounted return where a dataset
has no references), smoothed by a trailing moving average over the last
:data:`WINDOW` evaluations; a run's **final score** is that average at its last
evaluation. Groups are (task, reward source): ``GT``, ``Zero``, or the reward run's
method / acquisition. Tables and figures:

* return curves: per task, mean ± 95 % percentile-bootstrap CI over seeds;
* final scores per group with CIs, the difference to GT and the fraction of the
  GT − Zero gap the learned reward recovers, ``(L − Z) / (G − Z)``;
* one-sided bootstrap tests (:func:`prefekf.maths.evaluation.stats.one_sided_bootstrap_test`): learned >
  Zero, GT > learned;
* rliable aggregates over tasks (Agarwal et al. 2021): IQM and mean with stratified
  bootstrap CIs (``rliable.library.get_interval_estimates``) and performance profiles
  (fraction of runs with final score > τ), on scores divided by 100.
"""

from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ...maths.evaluation.stats import one_sided_bootstrap_test
from ..rundir import OFFLINE_RL_KIND, RunDirError, iter_run_dirs, read_run
from .records import METHOD_NAMES, method_rank

__all__ = ["WINDOW", "OfflineRecord", "load_offline_rl", "final_scores", "curves", "tests", "rliable_aggregates",
           "reward_group"]

#: Evaluations in the trailing moving average.
WINDOW = 5


@dataclass
class OfflineRecord:
    """One complete offline-RL run directory."""

    path: Path
    config: dict[str, Any]
    rows: list[dict[str, Any]]
    summary: dict[str, Any]
    task: str
    group: str

    @property
    def seed(self) -> int:
        return int(self.config.get("seed", 0))

    def scores(self) -> np.ndarray:
        """Normalised scores per evaluation (returns where the dataset has no references)."""
        key = "normalized_score" if all(r.get("normalized_score") is not None for r in self.rows) else "return_mean"
        return np.asarray([np.nan if r.get(key) is None else float(r[key]) for r in self.rows], np.float64)

    def smoothed(self, window: int = WINDOW) -> np.ndarray:
        s = self.scores()
        c = np.concatenate([[0.0], np.cumsum(s)])
        i = np.arange(1, s.size + 1)
        lo = np.maximum(0, i - window)
        return (c[i] - c[lo]) / (i - lo)

    @property
    def steps(self) -> np.ndarray:
        return np.asarray([int(r["step"]) for r in self.rows])

    @property
    def final(self) -> float:
        s = self.smoothed()
        return float(s[-1]) if s.size else float("nan")


def reward_group(summary: dict[str, Any]) -> str:
    """``GT``, ``Zero``, ``<method> / <acquisition>`` or ``file`` for a run's reward."""
    rew = summary.get("reward", {}) if isinstance(summary.get("reward"), dict) else {}
    src = rew.get("source")
    if src in ("gt", "zero"):
        return {"gt": "GT", "zero": "Zero"}[src]
    if src == "learned":
        return f"{METHOD_NAMES.get(rew.get('method'), rew.get('method'))} / {rew.get('acquisition')}"
    return "file"


def _group_rank(g: str) -> tuple:
    if g in ("GT", "Zero"):
        return (0 if g == "GT" else 1, g)
    method = next((m for m, name in METHOD_NAMES.items() if g.startswith(name + " /")), g)
    return (2, method_rank(method), g.endswith("/ random"), g)


def load_offline_rl(root: str | Path) -> list[OfflineRecord]:
    """Every complete offline-RL run directory under ``root``."""
    from ..sweeps.presets import task_label

    out = []
    for d in iter_run_dirs(root, kind=OFFLINE_RL_KIND):
        files = read_run(d)
        if not files.rows:
            raise RunDirError(f"{d / 'metrics.json'}: field 'rows' is empty")
        summary = files.summary or {}
        out.append(OfflineRecord(d, files.config, files.rows, summary, task_label(str(files.config.get("dataset"))),
                                 reward_group(summary)))
    return sorted(out, key=lambda r: (r.task, _group_rank(r.group), r.seed))


def _by_group(records: list[OfflineRecord], per_task: bool = True) -> dict[tuple[str, str], list[OfflineRecord]]:
    g: dict[tuple[str, str], list[OfflineRecord]] = defaultdict(list)
    for r in records:
        g[(r.task if per_task else "all", r.group)].append(r)
    return dict(sorted(g.items(), key=lambda kv: (kv[0][0], _group_rank(kv[0][1]))))


def curves(records: list[OfflineRecord], est: Any) -> list[dict[str, Any]]:
    """Per (task, group, step): mean and 95 % CI over runs of the smoothed score."""
    rows = []
    for (task, group), rs in _by_group(records).items():
        n = max(len(r.rows) for r in rs)
        arr = np.full((len(rs), n), np.nan)
        for i, r in enumerate(rs):
            arr[i, : len(r.rows)] = r.smoothed()
        steps = max(rs, key=lambda r: len(r.rows)).steps
        ci = est.ci(arr)
        for j in range(n):
            rows.append({"task": task, "group": group, "step": int(steps[j]), "mean": float(ci.mean[j]),
                         "ci_low": float(ci.low[j]), "ci_high": float(ci.high[j]), "n": int(ci.n[j])})
    return rows


def final_scores(records: list[OfflineRecord], est: Any) -> list[dict[str, Any]]:
    """Per (task, group): the final smoothed score's mean [95 % CI], n, difference to GT
    and the recovered fraction of the GT − Zero gap."""
    groups = _by_group(records)
    means = {k: float(np.nanmean([r.final for r in rs])) for k, rs in groups.items()}
    rows = []
    for (task, group), rs in groups.items():
        c = est.ci(np.asarray([r.final for r in rs]))
        gt, zero = means.get((task, "GT")), means.get((task, "Zero"))
        gap = None if gt is None or zero is None or gt == zero else (float(c.mean) - zero) / (gt - zero)
        rows.append({"task": task, "group": group, "n": int(c.n), "final_mean": float(c.mean), "ci_low": float(c.low),
                     "ci_high": float(c.high), "minus_gt": None if gt is None else float(c.mean) - gt, "gap_recovered": gap,
                     "steps": int(max(r.steps[-1] for r in rs))})
    return rows


def tests(records: list[OfflineRecord], est: Any) -> list[dict[str, Any]]:
    """One-sided bootstrap tests per task: learned > Zero and GT > learned (and GT > Zero)."""
    groups = _by_group(records)
    rows = []
    for (task, group), rs in groups.items():
        pairs = [("GT", "Zero")] if group == "GT" else ([] if group == "Zero" else [(group, "Zero"), ("GT", group)])
        for a, b in pairs:
            ra, rb = groups.get((task, a)), groups.get((task, b))
            if not ra or not rb or len(ra) + len(rb) < 3:
                continue
            res = one_sided_bootstrap_test(np.asarray([r.final for r in ra]), np.asarray([r.final for r in rb]),
                                           n_resamples=est.n_resamples, seed=est.seed)
            rows.append({"task": task, "group_a": a, "group_b": b, "n_a": len(ra), "n_b": len(rb),
                         "mean_diff": float(res.mean_diff), "p_value": float(res.p_value), "cohens_d": float(res.cohens_d),
                         "ci95_lower": float(res.lower), "effect_size": res.effect_size})
    return rows


def rliable_aggregates(records: list[OfflineRecord], n_resamples: int, seed: int = 0) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """IQM and mean over tasks × seeds with stratified bootstrap CIs, and performance
    profiles, on final scores / 100 (only seeds every task has, per group).

    Returns ``(rows, profiles)``: rows ``{group, iqm, iqm_low, iqm_high, mean, …, runs}``;
    profiles ``{"tau": [...], group: {"fraction", "low", "high"}}``.
    """
    from ...common.extras import require

    rly = require("rliable.library", "offline-rl", "the offline-RL report's rliable aggregates")
    metrics = require("rliable.metrics", "offline-rl", "the offline-RL report's rliable aggregates")
    tasks = sorted({r.task for r in records})
    by = _by_group(records)
    scores: dict[str, np.ndarray] = {}
    for group in sorted({r.group for r in records}, key=_group_rank):
        per_task = [{r.seed: r.final / 100.0 for r in by.get((t, group), [])} for t in tasks]
        seeds = sorted(set.intersection(*(set(d) for d in per_task))) if all(per_task) else []
        if seeds:
            scores[group] = np.asarray([[d[s] for d in per_task] for s in seeds])  # [runs, tasks]
    if not scores:
        return [], {}
    np.random.seed(seed)  # rliable draws its bootstrap from NumPy's global generator
    agg = lambda x: np.array([metrics.aggregate_iqm(x), metrics.aggregate_mean(x)])  # noqa: E731
    point, ci = rly.get_interval_estimates(scores, agg, reps=int(n_resamples))
    rows = [{"group": g, "runs": int(scores[g].shape[0]), "tasks": len(tasks), "iqm": float(point[g][0]), "iqm_low": float(ci[g][0, 0]),
             "iqm_high": float(ci[g][1, 0]), "mean": float(point[g][1]), "mean_low": float(ci[g][0, 1]),
             "mean_high": float(ci[g][1, 1])} for g in scores]
    lo = min(float(v.min()) for v in scores.values())
    hi = max(float(v.max()) for v in scores.values())
    tau = np.linspace(min(0.0, lo), max(1.0, hi), 41)
    dist, dist_ci = rly.create_performance_profile(scores, tau, reps=int(n_resamples))
    profiles: dict[str, Any] = {"tau": tau.tolist()}
    for g in scores:
        profiles[g] = {"fraction": np.asarray(dist[g]).tolist(), "low": np.asarray(dist_ci[g][0]).tolist(),
                       "high": np.asarray(dist_ci[g][1]).tolist()}
    return rows, profiles
