"""The report's statistics as pure functions from run records to tables (lists of row
dicts), in the style of rliable's interval estimates: aggregation returns estimates and
intervals; :mod:`.figures` plots them, :mod:`.render` writes them.

Within a group, runs are pooled across tasks × seeds (paper appendix "Statistical
testing"): per-step mean with a 95 % percentile-bootstrap CI and the standard error; each
run's summary statistic is the normalised AUC of its test log-likelihood curve (mean
height over steps 0…B) or its final value. ``n`` always counts the finite values used.
Tests are one-sided bootstrap tests (:func:`prefekf.maths.evaluation.stats.one_sided_bootstrap_test`).
"""

from __future__ import annotations

import math
from collections import defaultdict
from typing import Any, Callable, Iterable, Sequence

import numpy as np

from ...maths.evaluation.stats import BootstrapCI, bootstrap_ci, normalized_auc, one_sided_bootstrap_test
from .records import (METHOD_NAMES, GroupKey, RunRecord, comparable, factor_label, fmt_value, group_label, method_rank, sort_key,
                      stack_curves)

__all__ = ["Estimator", "final_metrics", "curves", "tests", "runtime", "reliability", "series", "by_series", "auc_per_run",
           "warmup_table", "per_task_final", "ekf_vs_best_baseline", "SMALL_N"]

#: Below this many runs per group, statistics are marked as indicative only.
SMALL_N = 5


class Estimator:
    """Bootstrap settings shared by every table of one report."""

    def __init__(self, n_resamples: int = 10000, seed: int = 0):
        self.n_resamples, self.seed = n_resamples, seed

    def ci(self, x: np.ndarray) -> BootstrapCI:
        arr = np.asarray(x, np.float64)
        if arr.size == 0 or np.all(np.isnan(arr)):
            nan = np.full(arr.shape[1:] if arr.ndim == 2 else (), np.nan)
            return BootstrapCI(nan, nan, nan, nan, np.zeros(nan.shape, int))
        return bootstrap_ci(arr, n_resamples=self.n_resamples, seed=self.seed)


def auc_per_run(rs: Sequence[RunRecord], metric: str = "test_loglik") -> np.ndarray:
    """Normalised AUC of each run's curve (NaN steps dropped; NaN for an empty curve)."""
    out = []
    for r in rs:
        c = r.curve(metric)
        c = c[~np.isnan(c)]
        out.append(float(normalized_auc(c)) if c.size else np.nan)
    return np.asarray(out, np.float64)


def _group_fields(key: GroupKey) -> dict[str, Any]:
    m, a, f = key
    return {"group": group_label(m, a, f), "method": m, "acquisition": a, "settings": factor_label(f)}


def final_metrics(groups: dict[GroupKey, list[RunRecord]], est: Estimator) -> list[dict[str, Any]]:
    """Per group: mean, CI, SE and n of the final metrics and the normalised AUC."""
    rows = []
    for key, rs in groups.items():
        rec = {**_group_fields(key), "runs": len(rs)}
        for name, vals in (("final_test_loglik", [r.final() for r in rs]), ("auc", auc_per_run(rs)),
                           ("warmup_test_loglik", [r.curve()[0] for r in rs]), ("final_test_acc", [r.final("test_acc") for r in rs]),
                           ("final_ece", [r.final("ece") for r in rs]), ("final_brier", [r.final("brier") for r in rs])):
            c = est.ci(np.asarray(vals))
            rec.update({f"{name}_mean": float(c.mean), f"{name}_ci_low": float(c.low), f"{name}_ci_high": float(c.high),
                        f"{name}_se": float(c.se), f"{name}_n": int(c.n)})
        rows.append(rec)
    return rows


def warmup_table(groups: dict[GroupKey, list[RunRecord]], est: Estimator) -> list[dict[str, Any]]:
    """Per method (pooled over acquisitions that share the warm-up): the step-0 metrics."""
    by_method: dict[str, list[RunRecord]] = defaultdict(list)
    for (m, _, _), rs in groups.items():
        by_method[m] += rs
    rows = []
    for m in sorted(by_method, key=method_rank):
        c = est.ci(np.asarray([r.curve()[0] for r in by_method[m]]))
        rows.append({"method": m, "name": METHOD_NAMES.get(m, m), "n": int(c.n), "mean": float(c.mean), "ci_low": float(c.low),
                     "ci_high": float(c.high)})
    return rows


def per_task_final(groups: dict[GroupKey, list[RunRecord]], est: Estimator) -> list[dict[str, Any]]:
    """:func:`final_metrics` per task and group (step-0 and final values, AUC, … over the
    task's seeds), each row with its ``task``."""
    return [{"task": task, **final_metrics({key: [r for r in rs if r.task == task]}, est)[0], "factors": key[2]}
            for key, rs in groups.items() for task in sorted({r.task for r in rs})]


def _own_options(x: dict[str, Any]) -> bool:
    """Whether a :func:`per_task_final` row has method options of its own among its
    settings (such a row is not comparable across methods)."""
    factors = x.get("factors")
    if factors is None:  # a row without its factors: only one without settings compares
        return bool(x["settings"])
    return any(k.startswith("method_options.") for k, _ in factors)


def ekf_vs_best_baseline(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per task, active acquisition and shared settings (e.g. ``pool_size``; from
    :func:`per_task_final` rows without method options of their own): active
    PreferenceEKF's mean final test log-likelihood against the best baseline's with the
    same acquisition and settings; ``margin`` > 0 when the EKF is ahead."""
    out = []
    active = [x for x in rows if x["acquisition"] != "random" and not _own_options(x)]
    shared = lambda x: comparable(x.get("factors") or ())  # noqa: E731
    for task, acq, factors in sorted({(x["task"], x["acquisition"], shared(x)) for x in active}, key=lambda k: (k[0], k[1], sort_key(k[2]))):
        here = [x for x in active if x["task"] == task and x["acquisition"] == acq and shared(x) == factors]
        ekf = [x for x in here if x["method"] == "ekf"]
        base = [x for x in here if x["method"] != "ekf" and math.isfinite(x["final_test_loglik_mean"])]
        if not ekf or not base:
            continue
        best = max(base, key=lambda x: x["final_test_loglik_mean"])
        out.append({"task": task, "settings": factor_label(factors), "acquisition": acq, "ekf_final": ekf[0]["final_test_loglik_mean"],
                    "ekf_n": ekf[0]["runs"], "best_baseline": best["method"], "best_final": best["final_test_loglik_mean"],
                    "best_n": best["runs"], "margin": ekf[0]["final_test_loglik_mean"] - best["final_test_loglik_mean"],
                    "factors": factors})
    return out


def curves(groups: dict[GroupKey, list[RunRecord]], metric: str, est: Estimator, *, by_task: bool = False) -> list[dict[str, Any]]:
    """Per group (and task), per step: mean, 95 % CI, SE and n of ``metric``."""
    rows = []
    for key, rs in groups.items():
        parts = sorted({r.task for r in rs}) if by_task else [None]
        for task in parts:
            sub = [r for r in rs if task is None or r.task == task]
            c = est.ci(stack_curves([r.curve(metric) for r in sub]))
            extra = {"task": task} if by_task else {}
            rows += [{**extra, **_group_fields(key), "metric": metric, "step": t, "n": int(c.n[t]), "mean": float(c.mean[t]),
                      "ci_low": float(c.low[t]), "ci_high": float(c.high[t]), "se": float(c.se[t])} for t in range(len(c.mean))]
    return rows


def _test_pairs(groups: dict[GroupKey, list[RunRecord]]) -> Iterable[tuple[str, GroupKey, GroupKey]]:
    for (m, a, f) in groups:
        if a != "random" and (m, "random", f) in groups:
            extra = f" · {factor_label(f)}" if f else ""
            yield f"{METHOD_NAMES.get(m, m)} (A vs. R, {a}){extra}", (m, a, f), (m, "random", f)
    for (m, a, f) in groups:
        if m != "ekf" or a == "random":
            continue
        for (mb, ab, fb) in groups:
            if mb != "ekf" and ab == a and comparable(fb) == comparable(f):
                extra = f" · {factor_label(f)}" if f else ""
                yield f"EKF vs. {METHOD_NAMES.get(mb, mb)} ({a}){extra}", (m, a, f), (mb, ab, fb)


def tests(groups: dict[GroupKey, list[RunRecord]], est: Estimator) -> list[dict[str, Any]]:
    """The paper's one-sided tests: each method's active vs random variant, and active EKF
    vs each baseline's active variant, on normalised AUC and final log-likelihood."""
    rows: list[dict[str, Any]] = []
    per_run: dict[str, Callable[[Sequence[RunRecord]], np.ndarray]] = {
        "normalised AUC": auc_per_run, "final log-lik": lambda rs: np.asarray([r.final() for r in rs])}
    for name, ka, kb in _test_pairs(groups):
        for metric, values in per_run.items():
            a, b = values(groups[ka]), values(groups[kb])
            na, nb = int(np.sum(np.isfinite(a))), int(np.sum(np.isfinite(b)))
            if na < 1 or nb < 1 or na + nb < 3:
                continue
            t = one_sided_bootstrap_test(a[np.isfinite(a)], b[np.isfinite(b)], n_resamples=est.n_resamples, seed=est.seed)
            rows.append({"test": name, "metric": metric, "group_a": group_label(*ka), "group_b": group_label(*kb), "n_a": t.n_a,
                         "n_b": t.n_b, "mean_a": t.mean_a, "mean_b": t.mean_b, "mean_diff": t.mean_diff, "p_value": t.p_value,
                         "cohens_d": t.cohens_d, "effect_size": t.effect_size, "ci95_lower": t.lower,
                         "small_n": min(t.n_a, t.n_b) < SMALL_N})
    return rows


def runtime(groups: dict[GroupKey, list[RunRecord]]) -> list[dict[str, Any]]:
    """Per group: total, update and acquisition time, and the ratio to PreferenceEKF with the
    same acquisition and shared settings."""
    ekf_means: dict[tuple, float] = {}
    for (m, a, f), rs in groups.items():
        if m == "ekf":
            ekf_means.setdefault((a, comparable(f)), float(np.nanmean([r.total_s for r in rs])))
    rows = []
    for key, rs in groups.items():
        m, a, f = key
        tot = np.asarray([r.total_s for r in rs])
        ok = np.isfinite(tot)
        mean = float(np.mean(tot[ok])) if ok.any() else float("nan")
        ref = ekf_means.get((a, comparable(f)))
        rows.append({**_group_fields(key), "n": int(ok.sum()), "total_s_mean": mean,
                     "total_s_sd": float(np.std(tot[ok], ddof=1)) if ok.sum() > 1 else float("nan"),
                     "update_s_mean": float(np.nanmean([r.timing("total_update_s") for r in rs])),
                     "acquire_s_mean": float(np.nanmean([r.timing("total_acquire_s") for r in rs])),
                     "ratio_to_ekf": mean / ref if ref else float("nan")})
    return rows


def _pooled_bins(rel: list[dict[str, Any]]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    edges = np.asarray(rel[0]["edges"], np.float64)
    counts, sp, sy = (np.zeros(len(edges) - 1) for _ in range(3))
    for d in rel:
        n = np.asarray(d["count"], np.float64)
        mp = np.asarray([np.nan if v is None else v for v in d["mean_pred"]], np.float64)
        fq = np.asarray([np.nan if v is None else v for v in d["freq"]], np.float64)
        counts += n
        sp += np.where(n > 0, n * np.nan_to_num(mp), 0.0)
        sy += np.where(n > 0, n * np.nan_to_num(fq), 0.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        return edges, counts, np.where(counts > 0, sp / counts, np.nan), np.where(counts > 0, sy / counts, np.nan)


def reliability(groups: dict[GroupKey, list[RunRecord]]) -> list[dict[str, Any]]:
    """Per group and bin: the final reliability diagrams pooled over runs (bins weighted by
    their counts)."""
    rows = []
    for key, rs in groups.items():
        rel = [r.summary.get("reliability") for r in rs if r.summary.get("reliability")]
        if not rel:
            continue
        edges, counts, mean_pred, freq = _pooled_bins(rel)
        rows += [{**_group_fields(key), "bin": b, "bin_low": float(edges[b]), "bin_high": float(edges[b + 1]), "count": int(counts[b]),
                  "mean_pred": float(mean_pred[b]), "freq": float(freq[b])} for b in range(len(counts))]
    return rows


def by_series(runs: Iterable[RunRecord], head: Callable[[RunRecord], tuple], vary: Callable[[RunRecord], Any],
              exclude: Sequence[str]) -> dict[tuple, dict[Any, list[RunRecord]]]:
    """``{(head..., other settings): {varied value: runs}}`` — runs that differ in settings
    other than the varied ones are kept apart, not pooled."""
    out: dict[tuple, dict[Any, list[RunRecord]]] = defaultdict(lambda: defaultdict(list))
    for r in runs:
        others = tuple((k, v) for k, v in r.factors if k not in exclude)
        out[(*head(r), others)][vary(r)].append(r)
    return dict(sorted(out.items(), key=lambda kv: (method_rank(str(kv[0][0])), sort_key(kv[0][1:]))))


_PER_RUN: dict[str, Callable[[Sequence[RunRecord]], np.ndarray]] = {
    "total_s": lambda rs: np.asarray([r.total_s for r in rs]),
    "final_test_loglik": lambda rs: np.asarray([r.final() for r in rs]),
    "normalised_auc": auc_per_run,
}


def series(groups: dict[tuple, dict[Any, list[RunRecord]]], metrics: Sequence[str], xvalue: Callable[[Any, list], float],
           label: Callable[[tuple], str], est: Estimator) -> list[dict[str, Any]]:
    """One row per (series, x point, metric): mean, CI, SE and n of a per-run value.
    Series with a single point are left out when some series has several."""
    if any(len(pts) > 1 for pts in groups.values()):
        groups = {k: pts for k, pts in groups.items() if len(pts) > 1}
    rows = []
    for skey, pts in groups.items():
        for x, v, rs in sorted(((xvalue(v, rs), v, rs) for v, rs in pts.items()), key=lambda t: t[0]):
            for metric in metrics:
                c = est.ci(_PER_RUN[metric](rs))
                rows.append({"series": label(skey), "series_key": skey, "x": x, "setting": fmt_value(v), "metric": metric,
                             "n": int(c.n), "mean": float(c.mean), "ci_low": float(c.low), "ci_high": float(c.high), "se": float(c.se)})
    return rows
