"""The report: a list of sections, each turning tables from :mod:`.aggregate` into
markdown, CSV files and figures.

:func:`make_report` reads every complete run directory under RESULTS_DIR and writes

    RESULTS_DIR/report.md             the report (configuration, machine, date, runs,
                                      tables, figures), readable without the code
    RESULTS_DIR/figures/*.png|*.csv   each figure and the data behind it
    RESULTS_DIR/tables/*.csv|*.md     final metrics, statistical tests, runtime
"""

from __future__ import annotations

import csv
import json
import math
import os
import time
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from ..rundir import OFFLINE_RL_KIND, RunDirError, iter_run_dirs, os_error, read_json
from . import aggregate as agg
from .figures import Style, legend, plot_curves, plot_reliability, plot_runtime, plot_series
from .offline_rl_section import offline_rl_header, offline_rl_section
from .per_task_section import per_task
from .records import METHOD_NAMES, GroupKey, RunRecord, factor_label, fmt_value, group_label, group_runs, load_results, method_rank

__all__ = ["make_report", "SECTIONS"]


@dataclass
class Report:
    """What every section reads: the runs, their groups, and where to write."""

    root: Path
    runs: list[RunRecord]
    groups: dict[GroupKey, list[RunRecord]]
    est: agg.Estimator
    style: Style

    @property
    def fig(self) -> Path:
        return self.root / "figures"

    @property
    def tab(self) -> Path:
        return self.root / "tables"

    def save(self, fig: Any, name: str) -> None:
        import matplotlib.pyplot as plt

        fig.tight_layout()
        fig.savefig(self.fig / f"{name}.png", dpi=110)
        plt.close(fig)


# ---------------------------------------------------------------------------- writing helpers


def _csv_value(v: Any) -> Any:
    if isinstance(v, float):
        return "" if not math.isfinite(v) else f"{v:.6g}"
    if isinstance(v, tuple):
        return fmt_value(v)
    return v


def write_csv(path: Path, rows: list[dict[str, Any]], columns: Sequence[str] | None = None) -> None:
    columns = [c for c in (columns or (rows[0].keys() if rows else [])) if c != "series_key"]
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=columns, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow({k: _csv_value(r.get(k)) for k in columns})


def md_table(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(str(x) for x in r) + " |" for r in rows]
    return "\n".join(lines)


def num(x: float | None, digits: int = 3) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "–" if x is None or math.isnan(x) else ("∞" if x > 0 else "−∞")
    return f"{x:.{digits}f}"


def _p(p: float, n_resamples: int) -> str:
    floor = max(0.001, 1.0 / n_resamples)
    return f"< {floor:g}" if p < floor else f"{p:.3f}"


def _link(name: str, kind: str = "figures") -> str:
    return f"[{name}]({kind}/{name})"


def _kv(d: dict[str, Any]) -> str:
    return ", ".join(f"`{k}={json.dumps(v) if not isinstance(v, str) else v}`" for k, v in d.items())


def _optional_json(path: Path) -> Any:
    try:
        return read_json(path, expect=None)
    except RunDirError:
        return None


def _ci_cell(rec: dict[str, Any], name: str) -> str:
    return f"{num(rec[f'{name}_mean'])} [{num(rec[f'{name}_ci_low'])}, {num(rec[f'{name}_ci_high'])}]"


# ---------------------------------------------------------------------------- sections


def header(r: Report) -> str:
    sweep = _optional_json(r.root / "sweep.json")
    sweep = sweep if isinstance(sweep, dict) else None
    failures = _optional_json(r.root / "failures.json") or []
    tasks = sorted({x.task for x in r.runs})
    seeds = sorted({x.seed for x in r.runs})
    lines = [f"# prefekf sweep report{': ' + str(sweep['name']) if sweep and sweep.get('name') else ''}", "",
             f"Generated {time.strftime('%Y-%m-%d %H:%M:%S %Z')} from `{r.root}`.", "", "## Configuration", ""]
    if sweep:
        spec = sweep.get("spec", {}) if isinstance(sweep.get("spec"), dict) else {}
        acq = list(spec.get("acquisitions", []))
        if spec.get("include_random") and "random" not in acq:
            acq.append("random")
        c, m = sweep.get("counts") or {}, sweep.get("machine") or {}
        rows = [
            ("sweep", f"{sweep.get('name')} ({'paper scale' if spec.get('paper_scale') else 'small scale'})"),
            ("tasks", ", ".join(f"`{t}`" for t in spec.get("tasks", []))),
            ("seeds", ", ".join(str(s) for s in spec.get("seeds", []))),
            ("methods", ", ".join(spec.get("methods", []))),
            ("acquisitions", ", ".join(acq)),
            ("settings for every run", _kv(spec.get("base", {})) or "run defaults"),
            ("extra grid axes", _kv(spec.get("grid", {})) or "none"),
            ("per-method settings", _kv(spec.get("method_overrides", {})) or "none"),
            ("backend", f"{sweep.get('backend')}" + (f" (Ray at {sweep.get('ray_address')})" if sweep.get("ray_address") else "")),
            ("started / finished", f"{sweep.get('started')} / {sweep.get('finished') or 'not finished'}"),
            ("last sweep invocation", f"{c.get('planned', '?')} planned · {c.get('done', '?')} run · {c.get('skipped', '?')} skipped "
                                      f"(already complete) · {c.get('resumed', 0)} resumed · {c.get('failed', '?')} failed"),
            ("machine (driver)", f"{m.get('hostname')} · {m.get('processor')} · {m.get('cpu_count')} CPUs · Python {m.get('python')} · "
                                 f"prefekf {m.get('prefekf')}"),
        ]
        history = [h for h in sweep.get("history") or [] if isinstance(h, dict)]
        if history:
            lines.append("Of the last sweep invocation; this folder was filled by "
                         f"{len(history) + 1} invocations, listed below, and the report covers the runs of all of them.")
            lines.append("")
        lines.append(md_table(["", ""], rows))
        if history:
            lines += ["", md_table(["invocation", "grid", "started", "finished", "planned · done · skipped · failed"],
                                   [[str(i + 1), str(h.get("grid", "?")), str(h.get("started", "?")), str(h.get("finished") or "not finished"),
                                     " · ".join(str((h.get("counts") or {}).get(k, "?")) for k in ("planned", "done", "skipped", "failed"))]
                                    for i, h in enumerate([*history, sweep])])]
    else:
        lines.append("No `sweep.json` here: the runs below were collected from the folder as they are.")
    env = r.runs[0].summary.get("environment", {})
    dates = [str(x.summary.get("environment", {}).get("date", "?"))[:10] for x in r.runs]
    lines += ["", f"Runs executed with JAX {env.get('jax')} on {env.get('jax_backend')} ({env.get('processor')}, "
                  f"{env.get('cpu_count')} CPUs; first run's record), dates {min(dates)} … {max(dates)}.", "", "## Runs", "",
              f"**{len(r.runs)} complete runs** over {len(tasks)} task(s) ({', '.join(f'`{t}`' for t in tasks)}) and {len(seeds)} "
              f"seed(s) ({', '.join(map(str, seeds))})"
              + (f"; {len(failures)} run(s) failed in the last sweep invocation (tracebacks in `failures.json`)." if failures else "."), ""]
    counts = [[group_label(*key)] + [sum(x.task == t for x in rs) for t in tasks] + [len(rs)] for key, rs in r.groups.items()]
    lines.append(md_table(["group"] + tasks + ["total"], counts))
    return "\n".join(lines)


def how_to_read(r: Report) -> str:
    return "\n".join([
        "## How to read this report", "",
        "- **Test log-likelihood**: mean Bradley–Terry log-likelihood (natural log) of the held-out test preference labels under "
        "the model's posterior predictive; higher is better, chance is −0.693. Step 0 is after the warm-up pairs, step t after t "
        "queried labels. Active and random runs of a method with the same seed share the warm-up pairs and the step-0 belief.",
        "- **Groups**: runs with the same method, acquisition function and settings, pooled across tasks and seeds. *Active* = an "
        "informative acquisition (InfoGain, disagreement, entropy), *random* = random querying.",
        f"- **Aggregation**: per-step mean over the pooled runs with a 95 % percentile-bootstrap confidence interval "
        f"({r.est.n_resamples} resamples of whole runs) and the standard error (sd/√n); n counts the runs with a finite value.",
        "- **Normalised AUC**: per run, the area under its log-likelihood curve (trapezoid rule over steps 0…B) divided by B, i.e. "
        "the curve's mean height — it rewards learning fast, not only the end point.",
        "- **Tests**: one-sided bootstrap test of H1 \"group A has a higher mean than group B\" (unpaired, null distribution by "
        "shifting both groups to the pooled mean); *p* is the fraction of null resamples with a difference at least the observed "
        "one; Cohen's *d* uses the pooled sd (|d| < 0.2 negligible, < 0.5 small, < 0.8 medium, else large); the 95 % interval is "
        f"one-sided, (lower bound, ∞). With fewer than {agg.SMALL_N} runs in a group the statistics are marked *indicative*: "
        "bootstrap intervals and p-values from so few runs are unreliable.",
        "- **ECE**: expected calibration error over 10 equal-width probability bins; **Brier**: mean squared error of the "
        "predicted preference probability.",
    ])


def final_table(r: Report) -> str:
    rows = agg.final_metrics(r.groups, r.est)
    write_csv(r.tab / "final_metrics.csv", rows)
    md = [[x["group"], x["final_test_loglik_n"] if x["final_test_loglik_n"] == x["runs"] else f"{x['final_test_loglik_n']} of {x['runs']}"]
          + [_ci_cell(x, n) for n in ("final_test_loglik", "auc", "final_test_acc", "final_ece", "final_brier")]
          + ["indicative (small n)" if x["final_test_loglik_n"] < agg.SMALL_N else ""] for x in rows]
    table = md_table(["group", "n", "final test log-lik", "normalised AUC", "final accuracy", "final ECE", "final Brier", "note"], md)
    (r.tab / "final_metrics.md").write_text(table + "\n")
    warm = agg.warmup_table(r.groups, r.est)
    wmd = md_table(["method", "n", "test log-lik after warm-up (step 0)"],
                   [[w["name"], w["n"], f"{num(w['mean'])} [{num(w['ci_low'])}, {num(w['ci_high'])}]"] for w in warm])
    write_csv(r.tab / "warmup_metrics.csv", warm)
    return "\n".join(["## Final metrics", "", "Mean [95 % bootstrap CI] over the pooled runs of each group.", "", table, "",
                      "The warm-up point (step 0) per method, pooled over its acquisitions:", "", wmd, "",
                      f"Data: {_link('final_metrics.csv', 'tables')}, {_link('warmup_metrics.csv', 'tables')}."])


def loglik_curves(r: Report) -> str:
    import matplotlib.pyplot as plt

    rows = agg.curves(r.groups, "test_loglik", r.est)
    fig, ax = plt.subplots(figsize=(8, 5))
    plot_curves(ax, rows, r.style)
    ax.set_xlabel("labels queried after warm-up")
    ax.set_ylabel("test log-likelihood")
    ax.set_title("Test log-likelihood, pooled over tasks × seeds (mean, 95 % bootstrap CI)")
    ax.grid(alpha=0.3)
    legend(ax)
    r.save(fig, "loglik_curves")
    write_csv(r.fig / "loglik_curves.csv", rows)
    return "\n".join(["## Test log-likelihood", "", "Active querying solid (disagreement dash-dot, entropy dotted), random querying "
                      "dashed; bands are 95 % bootstrap CIs.", "", "![test log-likelihood](figures/loglik_curves.png)", "",
                      f"Data: {_link('loglik_curves.csv')}."])


def stats_table(r: Report) -> str:
    rows = agg.tests(r.groups, r.est)
    cols = ["test", "metric", "group_a", "group_b", "n_a", "n_b", "mean_a", "mean_b", "mean_diff", "p_value", "cohens_d",
            "effect_size", "ci95_lower", "small_n"]
    write_csv(r.tab / "stats.csv", rows, cols)
    md = [[x["test"], x["metric"], f"{x['n_a']} / {x['n_b']}", num(x["mean_diff"]), _p(x["p_value"], r.est.n_resamples),
           f"{num(x['cohens_d'], 2)} ({x['effect_size']})", f"({num(x['ci95_lower'])}, ∞)", "indicative (small n)" if x["small_n"] else ""]
          for x in rows]
    table = md_table(["test", "metric", "n (A / B)", "mean diff", "p-value", "Cohen's d", "95 % CI", "note"], md)
    (r.tab / "stats.md").write_text(table + "\n")
    body = table if rows else ("_No pairs of groups to compare (needs active and random runs of a method, or active EKF and a "
                               "baseline with the same acquisition)._")
    return "\n".join(["## Statistical tests (the paper's table)", "",
                      "One-sided bootstrap tests of H1: mean(A) > mean(B). *A vs. R*: a method's active variant against its random "
                      "variant; *EKF vs. X*: active PreferenceEKF against baseline X's active variant (same acquisition and "
                      "settings). Summary statistic per run: normalised AUC of the test log-likelihood curve (the paper's), and "
                      "the final test log-likelihood.", "", body, "",
                      f"Data: {_link('stats.csv', 'tables')}, {_link('stats.md', 'tables')}."])


def runtime(r: Report) -> str:
    import matplotlib.pyplot as plt

    rows = agg.runtime(r.groups)
    write_csv(r.tab / "runtime.csv", rows)
    write_csv(r.fig / "runtime.csv", rows)
    table = md_table(["group", "n", "total time (s), mean ± sd", "belief updates (s)", "acquisition (s)", "× EKF"],
                     [[x["group"], x["n"], f"{num(x['total_s_mean'], 1)} ± {num(x['total_s_sd'], 1)}", num(x["update_s_mean"], 2),
                       num(x["acquire_s_mean"], 2), num(x["ratio_to_ekf"], 2)] for x in rows])
    (r.tab / "runtime.md").write_text(table + "\n")
    fig, ax = plt.subplots(figsize=(max(6, 0.6 * len(rows) + 2), 4.5))
    plot_runtime(ax, rows, r.style)
    ax.set_title("Total time per run (mean ± sd; hatched = random querying)")
    r.save(fig, "runtime")
    return "\n".join(["## Runtime", "",
                      "Total wall time per run (data loading, set-up, compilation, warm-up, all updates, acquisitions and "
                      "evaluations), mean ± sd over runs; belief-update and acquisition columns are the mean summed time of those "
                      "steps per run; × EKF is the ratio of mean total times to PreferenceEKF with the same acquisition.", "", table, "",
                      "![runtime](figures/runtime.png)", "", f"Data: {_link('runtime.csv')}, {_link('runtime.csv', 'tables')}."])


def calibration(r: Report) -> str:
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    rows = []
    for ax, metric, name in zip(axes, ("ece", "brier"), ("ECE (10 bins)", "Brier score")):
        part = agg.curves(r.groups, metric, r.est)
        plot_curves(ax, part, r.style)
        rows += part
        ax.set_xlabel("labels queried after warm-up")
        ax.set_ylabel(name)
        ax.grid(alpha=0.3)
    legend(axes[1])
    fig.suptitle("Calibration per step (lower is better; mean, 95 % bootstrap CI)")
    r.save(fig, "calibration")
    write_csv(r.fig / "calibration.csv", rows)
    return "\n".join(["## Calibration", "", "![ECE and Brier per step](figures/calibration.png)", "", f"Data: {_link('calibration.csv')}."])


def reliability(r: Report) -> str:
    import matplotlib.pyplot as plt

    rows = agg.reliability(r.groups)
    methods = sorted({k[0] for k in r.groups}, key=method_rank)
    ncol = min(3, len(methods))
    fig, axes = plt.subplots(math.ceil(len(methods) / ncol), ncol, figsize=(4.2 * ncol, 4.0 * math.ceil(len(methods) / ncol)),
                             squeeze=False)
    for ax, m in zip(axes.ravel(), methods):
        plot_reliability(ax, rows, r.style, method=m)
        ax.set_title(METHOD_NAMES.get(m, m), fontsize=9)
        legend(ax)
    for ax in axes.ravel()[len(methods):]:
        ax.axis("off")
    fig.suptitle("Reliability after the last label (10 bins, pooled over runs)")
    r.save(fig, "reliability")
    write_csv(r.fig / "reliability.csv", rows)
    return "\n".join(["## Reliability diagrams", "",
                      "Test pairs binned by predicted probability (10 equal-width bins) after the last label; per bin the mean "
                      "prediction against the observed frequency of A ≻ B, pooled over the group's runs (bins weighted by their "
                      "counts). The dotted diagonal is perfect calibration.", "", "![reliability diagrams](figures/reliability.png)", "",
                      f"Data: {_link('reliability.csv')}."])


def _series_section(r: Report, name: str, title: str, xlabel: str, groups, panels, xvalue, label, integer_x: bool) -> None:
    import matplotlib.pyplot as plt

    rows = agg.series(groups, [m for m, _ in panels], xvalue, label, r.est)
    fig, axes = plt.subplots(1, len(panels), figsize=(5.5 * len(panels), 4.2), squeeze=False)
    for ax, (metric, ylabel) in zip(axes.ravel(), panels):
        plot_series(ax, rows, metric, xlabel=xlabel, ylabel=ylabel, integer_x=integer_x)
    legend(axes.ravel()[-1])
    fig.suptitle(title)
    r.save(fig, name)
    write_csv(r.fig / f"{name}.csv", [{**x, xlabel: x["x"]} for x in rows])


def _series_label(skey: tuple) -> str:
    m, a, others = skey
    return f"{METHOD_NAMES.get(m, m)} / {a}" + (f" · {factor_label(others)}" if others else "")


_TIME_AND_FINAL = [("total_s", "total run time (s)"), ("final_test_loglik", "final test log-likelihood")]


def scaling_m(r: Report) -> str | None:
    by_method = defaultdict(set)
    for x in r.runs:
        by_method[x.method].add(x.num_samples)
    if not any(len(v) > 1 for v in by_method.values()):
        return None
    groups = agg.by_series(r.runs, lambda x: (x.method, x.acquisition), lambda x: x.num_samples, ("num_samples",))
    _series_section(r, "scaling_m", "Runtime and final log-likelihood vs number of samples M (mean, 95 % CI)", "M", groups,
                    _TIME_AND_FINAL, lambda v, rs: float(v or 0), _series_label, True)
    return "\n".join(["## Scaling with the number of samples M", "", "M = models sampled per acquisition and prediction (ensemble: "
                      "members).", "", "![scaling in M](figures/scaling_m.png)", "", f"Data: {_link('scaling_m.csv')}."])


def scaling_params(r: Report) -> str | None:
    by_method = defaultdict(set)
    for x in r.runs:
        by_method[x.method].add(x.config.model.hidden)
    if not any(len(v) > 1 for v in by_method.values()):
        return None
    groups = agg.by_series(r.runs, lambda x: (x.method, x.acquisition), lambda x: x.config.model.hidden, ("hidden",))
    _series_section(r, "scaling_params", "Runtime and final log-likelihood vs number of network parameters (mean, 95 % CI)",
                    "parameters |θ|", groups, _TIME_AND_FINAL,
                    lambda v, rs: float(np.mean([x.summary.get("num_params", np.nan) for x in rs])), _series_label, False)
    return "\n".join(["## Scaling with the network size", "", "Points are hidden-layer configurations (column `setting` in the "
                      "data), placed at their number of parameters |θ|.", "", "![scaling in parameters](figures/scaling_params.png)", "",
                      f"Data: {_link('scaling_params.csv')}."])


def _ekf_subspace(x: RunRecord) -> tuple[int, str]:
    opts = x.resolved.get("method", {}) if isinstance(x.resolved.get("method"), dict) else {}
    return int(x.config.method.options.get("subspace_dim", opts.get("subspace_dim", 200))), \
        str(x.config.method.options.get("subspace", opts.get("subspace", "svd")))


def subspace_ablation(r: Report) -> str | None:
    ekf = [x for x in r.runs if x.method == "ekf"]
    combos = {_ekf_subspace(x) for x in ekf}
    if len({d for d, _ in combos}) < 2 and len({s for _, s in combos}) < 2:
        return None
    groups = agg.by_series(ekf, lambda x: (_ekf_subspace(x)[1], x.acquisition), lambda x: _ekf_subspace(x)[0],
                           ("method_options.subspace_dim", "method_options.subspace"))
    _series_section(r, "subspace_ablation", "PreferenceEKF subspace ablation: dimension × construction (mean, 95 % CI)",
                    "subspace dimension d", groups,
                    [("normalised_auc", "normalised AUC of test log-lik"), ("final_test_loglik", "final test log-likelihood")],
                    lambda v, rs: float(v), lambda k: f"{k[0]} / {k[1]}" + (f" · {factor_label(k[2])}" if k[2] else ""), True)
    return "\n".join(["## Subspace ablation (PreferenceEKF)", "", "Lines: subspace construction (SVD of SGD iterates, or random "
                      "projection) and acquisition.", "", "![subspace ablation](figures/subspace_ablation.png)", "",
                      f"Data: {_link('subspace_ablation.csv')}."])


#: The report's sections in order; a section returning None does not apply to these runs.
SECTIONS: list[tuple[str, Callable[[Report], str | None]]] = [
    ("header", header), ("how to read", how_to_read), ("final metrics", final_table), ("log-likelihood curves", loglik_curves),
    ("per task", per_task), ("tests", stats_table), ("runtime", runtime), ("calibration", calibration),
    ("reliability", reliability), ("scaling in M (scaling_m.png): no method has runs with different M", scaling_m),
    ("scaling in network size (scaling_params.png): no method has runs with different hidden sizes", scaling_params),
    ("subspace ablation (subspace_ablation.png): the EKF runs do not vary the subspace", subspace_ablation),
    ("offline RL (offline_rl_curves.png): no offline-RL run directories", offline_rl_section),
]


def make_report(results_dir: str | os.PathLike, *, n_resamples: int = 10000, seed: int = 0,
                extra_sections: Sequence[tuple[str, Callable[[Report], str | None]]] = ()) -> Path:
    """Write ``report.md``, ``figures/`` and ``tables/`` under ``results_dir``; return the
    report's path. Raises RunDirError naming the folder if it holds no complete run, or a
    file that cannot be read or written."""
    import matplotlib

    matplotlib.use("Agg")
    root = Path(results_dir).expanduser()
    if not root.is_dir():
        raise RunDirError(f"{root}: is a file, not a results directory (a sweep's RESULTS_DIR or a folder of run directories)"
                          if root.exists() else f"{root}: results directory does not exist")
    runs = load_results(root)
    offline_only = not runs and any(iter_run_dirs(root, kind=OFFLINE_RL_KIND))
    if not runs and not offline_only:
        raise RunDirError(f"{root}: no complete run directories (with prefekf-run.json, config.json, metrics.json, …) found")
    try:
        (root / "figures").mkdir(exist_ok=True)
        (root / "tables").mkdir(exist_ok=True)
        groups = group_runs(runs)
        report = Report(root, runs, groups, agg.Estimator(n_resamples, seed), Style(list(groups), [group_label(*k) for k in groups]))
        texts, skipped = [], []
        sections = [("header", offline_rl_header), SECTIONS[-1]] if offline_only else SECTIONS
        for name, section in [*sections, *extra_sections]:
            text = section(report)
            (texts if text else skipped).append(text or name)
        notes = "\n".join(f"- {n}: skipped" for n in skipped) if skipped else "None: every figure applies to these runs."
        path = root / "report.md"
        path.write_text("\n\n".join([*texts, "## Figures not produced\n\n" + notes]) + "\n")
    except OSError as e:
        raise os_error(Path(getattr(e, "filename", None) or root), e) from None
    return path
