"""Aggregate a sweep's run directories into the paper's statistics, figures and a report.

:func:`make_report` reads every complete run directory under RESULTS_DIR (``config.json``,
``metrics.json``, ``summary.json``) and writes

    RESULTS_DIR/report.md             the report (configuration, machine, date, runs,
                                      tables, figures), readable without the code
    RESULTS_DIR/figures/*.png|*.csv   each figure and the data behind it
    RESULTS_DIR/tables/*.csv|*.md     final metrics, statistical tests, runtime

Runs are grouped by *(method, acquisition, settings)*, where the settings are the run
fields that vary across the runs present (e.g. ``num_samples``, ``hidden``,
``subspace_dim``) other than task and seed; within a group, runs are pooled across tasks ×
seeds (SPEC §5, paper App. "aggregation"): per-step mean with 95 % percentile-bootstrap CI
and standard error. Each run's summary statistic is the normalised AUC of its test
log-likelihood curve (:func:`prefekf.stats.normalized_auc`: mean height over steps 0…B).
Tests are one-sided, unpaired bootstrap tests (:func:`prefekf.stats.one_sided_bootstrap_test`).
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
from typing import Any, Iterable, Sequence

import numpy as np

from .config import with_legacy_defaults
from .stats import bootstrap_ci, normalized_auc, one_sided_bootstrap_test

__all__ = ["make_report", "load_results", "RunRecord"]

#: Settings that only the EKF uses (left out of other methods' group keys).
_EKF_ONLY = ("subspace_dim", "subspace")
_IGNORED = ("dataset", "seed", "method", "acquisition", "resolved", "model_chunk", "state_chunk")
_LINESTYLES = {"infogain": "-", "random": "--", "disagreement": "-.", "entropy": ":"}
_METHOD_NAMES = {"ekf": "PreferenceEKF", "ensemble": "DeepEnsemble", "dropout": "Dropout", "laplace": "Laplace", "llmcmc": "LLMCMC"}
_METHOD_ORDER = ("ekf", "ensemble", "dropout", "laplace", "llmcmc")


@dataclass
class RunRecord:
    """One complete run directory."""

    path: Path
    config: dict[str, Any]
    rows: list[dict[str, Any]]
    summary: dict[str, Any]
    task: str
    factors: tuple[tuple[str, Any], ...]  # varying settings, filled in by load_results

    @property
    def method(self) -> str:
        return self.config["method"]

    @property
    def acquisition(self) -> str:
        return self.config["acquisition"]

    @property
    def seed(self) -> int:
        return int(self.config["seed"])

    def curve(self, key: str = "test_loglik") -> np.ndarray:
        return np.asarray([np.nan if r.get(key) is None else r[key] for r in self.rows], np.float64)

    @property
    def total_s(self) -> float:
        return float(self.summary.get("timing", {}).get("total_s", np.nan))

    @property
    def num_samples(self) -> int | None:
        m = self.config.get("resolved", {}).get("num_samples", self.config.get("num_samples"))
        return None if m is None else int(m)


def _flat_settings(cfg: dict[str, Any]) -> dict[str, Any]:
    out = {k: _hashable(v) for k, v in cfg.items() if k not in _IGNORED and k != "method_options"}
    for k, v in (cfg.get("method_options") or {}).items():
        out[f"method_options.{k}"] = _hashable(v)
    if cfg.get("method") != "ekf":
        for k in _EKF_ONLY:
            out.pop(k, None)
    return out


def _hashable(v: Any) -> Any:
    if isinstance(v, list):
        return tuple(_hashable(x) for x in v)
    if isinstance(v, dict):
        return tuple(sorted((k, _hashable(x)) for k, x in v.items()))
    return v


def load_results(results_dir: str | os.PathLike) -> list[RunRecord]:
    """Every complete run directory under ``results_dir``, with its varying settings."""
    from .sweeps import iter_run_dirs, task_label

    runs: list[RunRecord] = []
    for d in iter_run_dirs(results_dir):
        try:
            cfg = with_legacy_defaults(json.loads((d / "config.json").read_text()))
            rows = json.loads((d / "metrics.json").read_text())["rows"]
            summary = json.loads((d / "summary.json").read_text())
        except (OSError, json.JSONDecodeError, KeyError) as e:
            raise ValueError(f"{d}: unreadable run files ({e})") from e
        runs.append(RunRecord(d, cfg, rows, summary, task_label(cfg.get("dataset", "?")), ()))
    flat = [_flat_settings(r.config) for r in runs]
    keys = sorted({k for f in flat for k in f})
    # A setting varies if two runs of the same method differ in it (absent counts as a value),
    # so method-specific options that are constant per method do not split the groups.
    by_method: dict[str, list[dict]] = defaultdict(list)
    for r, f in zip(runs, flat):
        by_method[r.method].append(f)
    missing = object()
    varying = [k for k in keys if any(len({f.get(k, missing) for f in fs}) > 1 for fs in by_method.values())]
    for r, f in zip(runs, flat):
        r.factors = tuple((k, f[k]) for k in varying if k in f)
    return runs


# ---------------------------------------------------------------------------- grouping helpers


def _fmt_value(v: Any) -> str:
    if isinstance(v, tuple):
        return "x".join(_fmt_value(x) for x in v)
    if isinstance(v, float):
        return f"{v:g}"
    return str(v)


def _factor_label(factors: Sequence[tuple[str, Any]]) -> str:
    return ", ".join(f"{k.replace('method_options.', '')}={_fmt_value(v)}" for k, v in factors)


def _group_label(method: str, acq: str, factors: Sequence[tuple[str, Any]]) -> str:
    s = f"{_METHOD_NAMES.get(method, method)} / {acq}"
    return f"{s} · {_factor_label(factors)}" if factors else s


def _method_rank(m: str) -> int:
    return _METHOD_ORDER.index(m) if m in _METHOD_ORDER else len(_METHOD_ORDER)


def _acq_rank(a: str) -> tuple[int, str]:
    return (1 if a == "random" else 0, a)


GroupKey = tuple[str, str, tuple]


def _groups(runs: Iterable[RunRecord]) -> dict[GroupKey, list[RunRecord]]:
    g: dict[GroupKey, list[RunRecord]] = defaultdict(list)
    for r in runs:
        g[(r.method, r.acquisition, r.factors)].append(r)
    return dict(sorted(g.items(), key=lambda kv: (_method_rank(kv[0][0]), kv[0][2], _acq_rank(kv[0][1]))))


def _stack(curves: list[np.ndarray]) -> np.ndarray:
    n = max(len(c) for c in curves)
    out = np.full((len(curves), n), np.nan)
    for i, c in enumerate(curves):
        out[i, : len(c)] = c
    return out


def _comparable(factors: tuple) -> tuple:
    """Settings shared by methods (EKF-only fields and method options left out)."""
    return tuple((k, v) for k, v in factors if k not in _EKF_ONLY and not k.startswith("method_options."))


# ---------------------------------------------------------------------------- output helpers


def _write_csv(path: Path, rows: list[dict[str, Any]], columns: Sequence[str] | None = None) -> None:
    columns = list(columns or (rows[0].keys() if rows else []))
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=columns)
        w.writeheader()
        for r in rows:
            w.writerow({k: _csv_value(r.get(k)) for k in columns})


def _csv_value(v: Any) -> Any:
    if isinstance(v, float):
        return "" if not math.isfinite(v) else f"{v:.6g}"
    if isinstance(v, tuple):
        return _fmt_value(v)
    return v


def _md_table(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    for r in rows:
        lines.append("| " + " | ".join(str(x) for x in r) + " |")
    return "\n".join(lines)


def _num(x: float, digits: int = 3) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "–" if x is None or math.isnan(x) else ("∞" if x > 0 else "−∞")
    return f"{x:.{digits}f}"


def _p(p: float, n_resamples: int) -> str:
    return f"< {max(0.001, 1.0 / n_resamples):g}" if p < max(0.001, 1.0 / n_resamples) else f"{p:.3f}"


class _Style:
    """Colour per (method, settings), line style per acquisition."""

    def __init__(self, keys: Sequence[GroupKey]):
        import matplotlib.pyplot as plt

        series = list(dict.fromkeys((m, f) for m, _, f in keys))
        cmap = plt.get_cmap("tab10" if len(series) <= 10 else "tab20")
        self.colors = {s: cmap(i % cmap.N) for i, s in enumerate(series)}

    def __call__(self, key: GroupKey) -> dict[str, Any]:
        m, a, f = key
        return {"color": self.colors[(m, f)], "ls": _LINESTYLES.get(a, (0, (3, 1, 1, 1, 1, 1)))}


# ---------------------------------------------------------------------------- the report


def make_report(results_dir: str | os.PathLike, *, n_resamples: int = 10000, seed: int = 0) -> Path:
    """Write ``report.md``, ``figures/`` and ``tables/`` under ``results_dir``; return the
    report's path. Raises ValueError (naming the folder) if it holds no complete run."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    root = Path(results_dir).expanduser()
    if not root.is_dir():
        raise FileNotFoundError(f"{root}: results directory does not exist")
    runs = load_results(root)
    if not runs:
        raise ValueError(f"{root}: no complete run directories (with config.json, metrics.json, summary.json, …) found")
    fig_dir, tab_dir = root / "figures", root / "tables"
    fig_dir.mkdir(exist_ok=True)
    tab_dir.mkdir(exist_ok=True)
    groups = _groups(runs)
    style = _Style(list(groups))
    ctx = _Ctx(root, runs, groups, style, n_resamples, seed, plt)
    sections: list[str] = []
    notes: list[str] = []
    sections.append(ctx.final_table())
    sections.append(ctx.loglik_curves())
    sections.append(ctx.per_task())
    sections.append(ctx.stats_table())
    sections.append(ctx.runtime())
    sections.append(ctx.calibration())
    sections.append(ctx.reliability())
    for fn in (ctx.scaling_m, ctx.scaling_params, ctx.subspace_ablation):
        text, note = fn()
        if text:
            sections.append(text)
        if note:
            notes.append(note)
    report = "\n\n".join([ctx.header(), ctx.how_to_read(), *sections, _notes(notes)]) + "\n"
    path = root / "report.md"
    path.write_text(report)
    return path


def _notes(notes: list[str]) -> str:
    if not notes:
        return "## Figures not produced\n\nNone: every figure applies to these runs."
    return "## Figures not produced\n\n" + "\n".join(f"- {n}" for n in notes)


class _Ctx:
    def __init__(self, root, runs, groups, style, n_resamples, seed, plt):
        self.root, self.runs, self.groups, self.style = root, runs, groups, style
        self.B, self.seed, self.plt = n_resamples, seed, plt
        self.fig, self.tab = root / "figures", root / "tables"

    # -- helpers
    def ci(self, x: np.ndarray):
        return bootstrap_ci(x, n_resamples=self.B, seed=self.seed)

    def save(self, fig, name: str) -> None:
        fig.tight_layout()
        fig.savefig(self.fig / f"{name}.png", dpi=110)
        self.plt.close(fig)

    def label(self, key: GroupKey) -> str:
        return _group_label(*key)

    def legend(self, ax) -> None:
        h, _ = ax.get_legend_handles_labels()
        if h:
            ax.legend(fontsize=7, loc="best", ncol=1 if len(h) <= 8 else 2)

    @staticmethod
    def link(name: str, kind: str = "figures") -> str:
        return f"[{name}]({kind}/{name})"

    # -- sections
    def header(self) -> str:
        sweep = _read_json(self.root / "sweep.json")
        failures = _read_json(self.root / "failures.json") or []
        tasks = sorted({r.task for r in self.runs})
        seeds = sorted({r.seed for r in self.runs})
        lines = [f"# prefekf sweep report{': ' + sweep['name'] if sweep and sweep.get('name') else ''}", "",
                 f"Generated {time.strftime('%Y-%m-%d %H:%M:%S %Z')} from `{self.root}`.", "",
                 "## Configuration", ""]
        if sweep:
            spec = sweep.get("spec", {})
            acq = list(spec.get("acquisitions", []))
            if spec.get("include_random") and "random" not in acq:
                acq.append("random")
            c = sweep.get("counts", {})
            m = sweep.get("machine", {})
            rows = [
                ("sweep", f"{sweep.get('name')} ({'paper scale' if spec.get('paper_scale') else 'small scale'})"),
                ("tasks", ", ".join(f"`{t}`" for t in spec.get("tasks", []))),
                ("seeds", ", ".join(str(s) for s in spec.get("seeds", []))),
                ("methods", ", ".join(spec.get("methods", []))),
                ("acquisitions", ", ".join(acq)),
                ("settings for every run", _kv(spec.get("base", {})) or "RunConfig defaults"),
                ("extra grid axes", _kv(spec.get("grid", {})) or "none"),
                ("per-method settings", _kv(spec.get("method_overrides", {})) or "none"),
                ("backend", f"{sweep.get('backend')}" + (f" (Ray at {sweep.get('ray_address')})" if sweep.get("ray_address") else "")),
                ("started / finished", f"{sweep.get('started')} / {sweep.get('finished') or 'not finished'}"),
                ("last sweep invocation", f"{c.get('planned', '?')} planned · {c.get('done', '?')} run · "
                                          f"{c.get('skipped', '?')} skipped (already complete) · {c.get('failed', '?')} failed"),
                ("machine (driver)", f"{m.get('hostname')} · {m.get('platform')} · {m.get('cpu_count')} CPUs · Python {m.get('python')} · prefekf {m.get('prefekf')}"),
            ]
            lines.append(_md_table(["", ""], rows))
            history = sweep.get("history") or []
            if history:
                lines += ["", f"Earlier sweep invocations on this folder ({len(history)}):", "",
                          _md_table(["sweep", "grid", "started", "finished", "counts"],
                                    [[h.get("name"), h.get("grid", ""), h.get("started"), h.get("finished") or "not finished",
                                      ", ".join(f"{k} {v}" for k, v in (h.get("counts") or {}).items())] for h in history])]
        else:
            lines.append("No `sweep.json` here: the runs below were collected from the folder as they are.")
        env = self.runs[0].summary.get("environment", {})
        lines += ["", f"Runs executed with JAX {env.get('jax')} on {env.get('jax_backend')} "
                      f"({env.get('processor')}, {env.get('cpu_count')} CPUs; first run's record), dates "
                      f"{min(_run_date(r) for r in self.runs)} … {max(_run_date(r) for r in self.runs)}.", "",
                  "## Runs", "",
                  f"**{len(self.runs)} complete runs** over {len(tasks)} task(s) ({', '.join(f'`{t}`' for t in tasks)}) "
                  f"and {len(seeds)} seed(s) ({', '.join(map(str, seeds))})"
                  + (f"; {len(failures)} run(s) failed in the last sweep invocation (tracebacks in `failures.json`)." if failures else "."),
                  ""]
        header = ["group"] + tasks + ["total"]
        rows = []
        for key, rs in self.groups.items():
            per = defaultdict(int)
            for r in rs:
                per[r.task] += 1
            rows.append([self.label(key)] + [per.get(t, 0) for t in tasks] + [len(rs)])
        lines.append(_md_table(header, rows))
        return "\n".join(lines)

    def how_to_read(self) -> str:
        return "\n".join([
            "## How to read this report", "",
            "- **Test log-likelihood**: mean Bradley–Terry log-likelihood (natural log) of the held-out test "
            "preference labels under the model's posterior predictive; higher is better, chance is −0.693. "
            "Step 0 is after the warm-up pairs, step t after t queried labels.",
            "- **Groups**: runs with the same method, acquisition function and settings, pooled across tasks and "
            "seeds. *Active* = an informative acquisition (InfoGain, disagreement, entropy), *random* = random querying.",
            "- **Aggregation**: per-step mean over the pooled runs with a 95 % percentile-bootstrap confidence "
            f"interval ({self.B} resamples of whole runs) and the standard error (sd/√n).",
            "- **Normalised AUC**: per run, the area under its log-likelihood curve (trapezoid rule over steps "
            "0…B) divided by B, i.e. the curve's mean height — it rewards learning fast, not only the end point.",
            "- **Tests**: one-sided bootstrap test of H1 \"group A has a higher mean than group B\" (unpaired, "
            "null distribution by shifting both groups to the pooled mean); *p* is the fraction of null "
            "resamples with a difference at least the observed one; Cohen's *d* uses the pooled sd "
            "(|d| < 0.2 negligible, < 0.5 small, < 0.8 medium, else large); the 95 % interval is one-sided, "
            "(lower bound, ∞), from the percentile bootstrap of the difference.",
            "- **ECE**: expected calibration error over 10 equal-width probability bins; **Brier**: mean squared "
            "error of the predicted preference probability.",
        ])

    def final_table(self) -> str:
        rows, md = [], []
        for key, rs in self.groups.items():
            auc = normalized_auc_runs(rs)
            rec = {"group": self.label(key), "method": key[0], "acquisition": key[1], "settings": _factor_label(key[2]), "n": len(rs)}
            cells = [self.label(key), len(rs)]
            for name, vals in (("final_test_loglik", [r.curve()[-1] for r in rs]), ("auc", auc),
                               ("final_test_acc", [r.curve("test_acc")[-1] for r in rs]),
                               ("final_ece", [r.curve("ece")[-1] for r in rs]), ("final_brier", [r.curve("brier")[-1] for r in rs])):
                c = self.ci(np.asarray(vals))
                rec.update({f"{name}_mean": float(c.mean), f"{name}_ci_low": float(c.low), f"{name}_ci_high": float(c.high), f"{name}_se": float(c.se)})
                cells.append(f"{_num(float(c.mean))} [{_num(float(c.low))}, {_num(float(c.high))}]")
            rows.append(rec)
            md.append(cells)
        _write_csv(self.tab / "final_metrics.csv", rows)
        table = _md_table(["group", "n", "final test log-lik", "normalised AUC", "final accuracy", "final ECE", "final Brier"], md)
        (self.tab / "final_metrics.md").write_text(table + "\n")
        return "\n".join(["## Final metrics", "", "Mean [95 % bootstrap CI] over the pooled runs of each group.", "",
                          table, "", f"Data: {self.link('final_metrics.csv', 'tables')}."])

    def _curve_rows(self, key: GroupKey, rs: list[RunRecord], metric: str, **extra) -> tuple[list[dict], Any]:
        mat = _stack([r.curve(metric) for r in rs])
        c = self.ci(mat)
        rows = [{**extra, "group": self.label(key), "method": key[0], "acquisition": key[1], "settings": _factor_label(key[2]),
                 "metric": metric, "step": t, "n": int(c.n[t]), "mean": float(c.mean[t]), "ci_low": float(c.low[t]),
                 "ci_high": float(c.high[t]), "se": float(c.se[t])} for t in range(mat.shape[1])]
        return rows, c

    def _plot_curve(self, ax, key, c) -> None:
        x = np.arange(len(c.mean))
        st = self.style(key)
        ax.plot(x, c.mean, label=self.label(key), lw=1.4, **st)
        ax.fill_between(x, c.low, c.high, color=st["color"], alpha=0.15, lw=0)

    def loglik_curves(self) -> str:
        fig, ax = self.plt.subplots(figsize=(8, 5))
        rows = []
        for key, rs in self.groups.items():
            r, c = self._curve_rows(key, rs, "test_loglik")
            rows += r
            self._plot_curve(ax, key, c)
        ax.set_xlabel("labels queried after warm-up")
        ax.set_ylabel("test log-likelihood")
        ax.set_title("Test log-likelihood, pooled over tasks × seeds (mean, 95 % bootstrap CI)")
        ax.grid(alpha=0.3)
        self.legend(ax)
        self.save(fig, "loglik_curves")
        _write_csv(self.fig / "loglik_curves.csv", rows)
        return "\n".join(["## Test log-likelihood", "",
                          "Active querying solid (disagreement dash-dot, entropy dotted), random querying dashed; bands are 95 % bootstrap CIs.", "",
                          "![test log-likelihood](figures/loglik_curves.png)", "",
                          f"Data: {self.link('loglik_curves.csv')}."])

    def per_task(self) -> str:
        tasks = sorted({r.task for r in self.runs})
        ncol = min(3, len(tasks))
        nrow = math.ceil(len(tasks) / ncol)
        fig, axes = self.plt.subplots(nrow, ncol, figsize=(5 * ncol, 3.6 * nrow), squeeze=False)
        rows = []
        for ax, task in zip(axes.ravel(), tasks):
            for key, rs in self.groups.items():
                sub = [r for r in rs if r.task == task]
                if not sub:
                    continue
                r, c = self._curve_rows(key, sub, "test_loglik", task=task)
                rows += r
                self._plot_curve(ax, key, c)
            ax.set_title(task, fontsize=9)
            ax.set_xlabel("labels")
            ax.set_ylabel("test log-lik")
            ax.grid(alpha=0.3)
        for ax in axes.ravel()[len(tasks):]:
            ax.axis("off")
        h, lab = axes.ravel()[0].get_legend_handles_labels()
        fig.legend(h, lab, loc="lower center", fontsize=7, ncol=min(4, max(1, len(h))), bbox_to_anchor=(0.5, 0.0))
        fig.tight_layout(rect=(0, 0.06 + 0.03 * math.ceil(len(h) / 4), 1, 1))
        fig.savefig(self.fig / "loglik_per_task.png", dpi=110)
        self.plt.close(fig)
        _write_csv(self.fig / "loglik_per_task.csv", rows)
        return "\n".join(["## Per task", "", "Each task's runs pooled over seeds (mean, 95 % bootstrap CI).", "",
                          "![per-task test log-likelihood](figures/loglik_per_task.png)", "",
                          f"Data: {self.link('loglik_per_task.csv')}."])

    def stats_table(self) -> str:
        rows: list[dict[str, Any]] = []
        g = self.groups

        def add(name: str, ka: GroupKey, kb: GroupKey) -> None:
            for metric, values in (("normalised AUC", normalized_auc_runs), ("final log-lik", lambda rs: np.asarray([r.curve()[-1] for r in rs]))):
                a, b = values(g[ka]), values(g[kb])
                if np.sum(~np.isnan(a)) < 1 or np.sum(~np.isnan(b)) < 1 or np.sum(~np.isnan(a)) + np.sum(~np.isnan(b)) < 3:
                    continue
                t = one_sided_bootstrap_test(a, b, n_resamples=self.B, seed=self.seed)
                rows.append({"test": name, "metric": metric, "group_a": self.label(ka), "group_b": self.label(kb),
                             "n_a": t.n_a, "n_b": t.n_b, "mean_a": t.mean_a, "mean_b": t.mean_b, "mean_diff": t.mean_diff,
                             "p_value": t.p_value, "cohens_d": t.cohens_d, "effect_size": t.effect_size, "ci95_lower": t.lower})

        for (m, a, f) in g:
            if a != "random" and (m, "random", f) in g:
                extra = f" · {_factor_label(f)}" if f else ""
                add(f"{_METHOD_NAMES.get(m, m)} (A vs. R, {a}){extra}", (m, a, f), (m, "random", f))
        for (m, a, f) in g:
            if m != "ekf" or a == "random":
                continue
            for (mb, ab, fb) in g:
                if mb != "ekf" and ab == a and _comparable(fb) == _comparable(f):
                    extra = f" · {_factor_label(f)}" if f else ""
                    add(f"EKF vs. {_METHOD_NAMES.get(mb, mb)} ({a}){extra}", (m, a, f), (mb, ab, fb))
        cols = ["test", "metric", "group_a", "group_b", "n_a", "n_b", "mean_a", "mean_b", "mean_diff", "p_value",
                "cohens_d", "effect_size", "ci95_lower"]
        _write_csv(self.tab / "stats.csv", rows, cols)
        md_rows = [[r["test"], r["metric"], f"{r['n_a']} / {r['n_b']}", _num(r["mean_diff"]), _p(r["p_value"], self.B),
                    f"{_num(r['cohens_d'], 2)} ({r['effect_size']})", f"({_num(r['ci95_lower'])}, ∞)"] for r in rows]
        table = _md_table(["test", "metric", "n (A / B)", "mean diff", "p-value", "Cohen's d", "95 % CI"], md_rows)
        (self.tab / "stats.md").write_text(table + "\n")
        body = table if rows else "_No pairs of groups to compare (needs active and random runs of a method, or active EKF and a baseline with the same acquisition)._"
        return "\n".join(["## Statistical tests (the paper's table)", "",
                          "One-sided bootstrap tests of H1: mean(A) > mean(B). *A vs. R*: a method's active variant against its "
                          "random variant; *EKF vs. X*: active PreferenceEKF against baseline X's active variant (same "
                          "acquisition and settings). Summary statistic per run: normalised AUC of the test log-likelihood "
                          "curve (the paper's), and the final test log-likelihood.", "",
                          body, "", f"Data: {self.link('stats.csv', 'tables')}, {self.link('stats.md', 'tables')}."])

    def runtime(self) -> str:
        rows, md = [], []
        ekf_means: dict[tuple, float] = {}
        for (m, a, f), rs in self.groups.items():
            if m == "ekf":
                ekf_means.setdefault((a, _comparable(f)), float(np.nanmean([r.total_s for r in rs])))
        for key, rs in self.groups.items():
            m, a, f = key
            tot = np.asarray([r.total_s for r in rs])
            upd = np.asarray([r.summary.get("timing", {}).get("total_update_s", np.nan) for r in rs], np.float64)
            acq = np.asarray([r.summary.get("timing", {}).get("total_acquire_s", np.nan) for r in rs], np.float64)
            ref = ekf_means.get((a, _comparable(f)))
            ratio = float(np.nanmean(tot)) / ref if ref else float("nan")
            sd = float(np.nanstd(tot, ddof=1)) if len(tot) > 1 else float("nan")
            rows.append({"group": self.label(key), "method": m, "acquisition": a, "settings": _factor_label(f), "n": len(rs),
                         "total_s_mean": float(np.nanmean(tot)), "total_s_sd": sd, "update_s_mean": float(np.nanmean(upd)),
                         "acquire_s_mean": float(np.nanmean(acq)), "ratio_to_ekf": ratio})
            md.append([self.label(key), len(rs), f"{_num(float(np.nanmean(tot)), 1)} ± {_num(sd, 1)}", _num(float(np.nanmean(upd)), 2),
                       _num(float(np.nanmean(acq)), 2), _num(ratio, 2)])
        _write_csv(self.tab / "runtime.csv", rows)
        _write_csv(self.fig / "runtime.csv", rows)
        table = _md_table(["group", "n", "total time (s), mean ± sd", "belief updates (s)", "acquisition (s)", "× EKF"], md)
        (self.tab / "runtime.md").write_text(table + "\n")
        fig, ax = self.plt.subplots(figsize=(max(6, 0.6 * len(rows) + 2), 4.5))
        x = np.arange(len(rows))
        colors = [self.style(k)["color"] for k in self.groups]
        hatches = ["//" if k[1] == "random" else "" for k in self.groups]
        bars = ax.bar(x, [r["total_s_mean"] for r in rows], yerr=[0 if not math.isfinite(r["total_s_sd"]) else r["total_s_sd"] for r in rows],
                      color=colors, capsize=3, edgecolor="black", lw=0.5)
        for b, h in zip(bars, hatches):
            b.set_hatch(h)
        ax.set_xticks(x, [r["group"] for r in rows], rotation=45, ha="right", fontsize=7)
        ax.set_ylabel("total run time (s)")
        ax.set_title("Total time per run (mean ± sd; hatched = random querying)")
        if len(rows) > 1 and max(r["total_s_mean"] for r in rows) > 20 * max(1e-9, min(r["total_s_mean"] for r in rows)):
            ax.set_yscale("log")
        ax.grid(alpha=0.3, axis="y")
        self.save(fig, "runtime")
        return "\n".join(["## Runtime", "",
                          "Total wall time per run (data loading, set-up, compilation, warm-up, all updates, acquisitions and "
                          "evaluations), mean ± sd over runs; belief-update and acquisition columns are the mean summed time of "
                          "those steps per run; × EKF is the ratio of mean total times to PreferenceEKF with the same acquisition.", "",
                          table, "", "![runtime](figures/runtime.png)", "",
                          f"Data: {self.link('runtime.csv')}, {self.link('runtime.csv', 'tables')}."])

    def calibration(self) -> str:
        fig, axes = self.plt.subplots(1, 2, figsize=(11, 4.2))
        rows = []
        for key, rs in self.groups.items():
            for ax, metric in zip(axes, ("ece", "brier")):
                r, c = self._curve_rows(key, rs, metric)
                rows += r
                self._plot_curve(ax, key, c)
        for ax, name in zip(axes, ("ECE (10 bins)", "Brier score")):
            ax.set_xlabel("labels queried after warm-up")
            ax.set_ylabel(name)
            ax.grid(alpha=0.3)
        self.legend(axes[1])
        fig.suptitle("Calibration per step (lower is better; mean, 95 % bootstrap CI)")
        self.save(fig, "calibration")
        _write_csv(self.fig / "calibration.csv", rows)
        return "\n".join(["## Calibration", "", "![ECE and Brier per step](figures/calibration.png)", "",
                          f"Data: {self.link('calibration.csv')}."])

    def reliability(self) -> str:
        methods = sorted({k[0] for k in self.groups}, key=_method_rank)
        ncol = min(3, len(methods))
        nrow = math.ceil(len(methods) / ncol)
        fig, axes = self.plt.subplots(nrow, ncol, figsize=(4.2 * ncol, 4.0 * nrow), squeeze=False)
        rows = []
        for ax, m in zip(axes.ravel(), methods):
            ax.plot([0, 1], [0, 1], color="grey", lw=0.8, ls=":")
            for key, rs in self.groups.items():
                if key[0] != m:
                    continue
                rel = [r.summary.get("reliability") for r in rs if r.summary.get("reliability")]
                if not rel:
                    continue
                edges = np.asarray(rel[0]["edges"], np.float64)
                counts = np.zeros(len(edges) - 1)
                sp = np.zeros_like(counts)
                sy = np.zeros_like(counts)
                for d in rel:
                    n = np.asarray(d["count"], np.float64)
                    mp = np.asarray([np.nan if v is None else v for v in d["mean_pred"]], np.float64)
                    fq = np.asarray([np.nan if v is None else v for v in d["freq"]], np.float64)
                    counts += n
                    sp += np.where(n > 0, n * np.nan_to_num(mp), 0.0)
                    sy += np.where(n > 0, n * np.nan_to_num(fq), 0.0)
                with np.errstate(invalid="ignore", divide="ignore"):
                    mean_pred = np.where(counts > 0, sp / counts, np.nan)
                    freq = np.where(counts > 0, sy / counts, np.nan)
                for b in range(len(counts)):
                    rows.append({"group": self.label(key), "method": m, "acquisition": key[1], "settings": _factor_label(key[2]),
                                 "bin": b, "bin_low": float(edges[b]), "bin_high": float(edges[b + 1]), "count": int(counts[b]),
                                 "mean_pred": float(mean_pred[b]), "freq": float(freq[b])})
                ok = counts > 0
                ax.plot(mean_pred[ok], freq[ok], marker="o", ms=3, label=f"{key[1]}" + (f" · {_factor_label(key[2])}" if key[2] else ""), **self.style(key))
            ax.set_title(_METHOD_NAMES.get(m, m), fontsize=9)
            ax.set_xlim(0, 1)
            ax.set_ylim(0, 1)
            ax.set_xlabel("mean predicted P(A ≻ B)")
            ax.set_ylabel("observed frequency")
            ax.grid(alpha=0.3)
            self.legend(ax)
        for ax in axes.ravel()[len(methods):]:
            ax.axis("off")
        fig.suptitle("Reliability after the last label (10 bins, pooled over runs)")
        self.save(fig, "reliability")
        _write_csv(self.fig / "reliability.csv", rows)
        return "\n".join(["## Reliability diagrams", "",
                          "Test pairs binned by predicted probability (10 equal-width bins) after the last label; per bin the "
                          "mean prediction against the observed frequency of A ≻ B, pooled over the group's runs (bins weighted "
                          "by their counts). The dotted diagonal is perfect calibration.", "",
                          "![reliability diagrams](figures/reliability.png)", "", f"Data: {self.link('reliability.csv')}."])

    # -- conditional figures
    def _series_plot(self, name: str, title: str, xlabel: str, series: dict[tuple, dict[Any, list[RunRecord]]],
                     panels: Sequence[tuple[str, str]], xvalue, label, integer_x: bool) -> list[dict]:
        """One line per series over its x points; per panel the mean and 95 % CI of a
        per-run value (``total_s``, ``final_test_loglik`` or ``normalised_auc``)."""
        from matplotlib.ticker import NullFormatter, ScalarFormatter

        per_run = {"total_s": lambda rs: np.asarray([r.total_s for r in rs]),
                   "final_test_loglik": lambda rs: np.asarray([r.curve()[-1] for r in rs]),
                   "normalised_auc": normalized_auc_runs}
        if any(len(pts) > 1 for pts in series.values()):  # lines, not lone points of other settings
            series = {k: pts for k, pts in series.items() if len(pts) > 1}
        fig, axes = self.plt.subplots(1, len(panels), figsize=(5.5 * len(panels), 4.2), squeeze=False)
        axes = axes.ravel()
        cmap = self.plt.get_cmap("tab10" if len(series) <= 10 else "tab20")
        rows, all_x = [], set()
        for i, (skey, pts) in enumerate(series.items()):
            items = sorted(((xvalue(v, rs), v, rs) for v, rs in pts.items()), key=lambda t: t[0])
            xs = np.asarray([t[0] for t in items], np.float64)
            all_x.update(xs.tolist())
            for ax, (metric, _) in zip(axes, panels):
                cis = [self.ci(per_run[metric](rs)) for _, _, rs in items]
                color = cmap(i % cmap.N)
                ax.plot(xs, [float(c.mean) for c in cis], marker="o", color=color, ls=_LINESTYLES.get(skey[1], "-"), label=label(skey))
                ax.fill_between(xs, [float(c.low) for c in cis], [float(c.high) for c in cis], color=color, alpha=0.15, lw=0)
                for (x, v, rs), c in zip(items, cis):
                    rows.append({"series": label(skey), xlabel: x, "setting": _fmt_value(v), "metric": metric, "n": len(rs),
                                 "mean": float(c.mean), "ci_low": float(c.low), "ci_high": float(c.high), "se": float(c.se)})
        for ax, (metric, ylabel) in zip(axes, panels):
            ax.set_xlabel(xlabel)
            ax.set_ylabel(ylabel)
            ax.set_xscale("log")
            ax.xaxis.set_minor_formatter(NullFormatter())
            if integer_x:
                ax.set_xticks(sorted(all_x))
                ax.xaxis.set_major_formatter(ScalarFormatter())
            if metric == "total_s":
                ys = [r["mean"] for r in rows if r["metric"] == "total_s" and r["mean"] > 0]
                if ys and max(ys) > 20 * min(ys):
                    ax.set_yscale("log")
            ax.grid(alpha=0.3)
        self.legend(axes[-1])
        fig.suptitle(title)
        self.save(fig, name)
        _write_csv(self.fig / f"{name}.csv", rows)
        return rows

    def _by_series(self, runs: Iterable[RunRecord], head, vary, exclude: Sequence[str]) -> dict[tuple, dict[Any, list[RunRecord]]]:
        """``{(head..., other settings): {varied value: runs}}`` — runs that differ in settings
        other than the varied ones are kept apart, not pooled."""
        out: dict[tuple, dict[Any, list[RunRecord]]] = defaultdict(lambda: defaultdict(list))
        for r in runs:
            others = tuple((k, v) for k, v in r.factors if k not in exclude)
            out[(*head(r), others)][vary(r)].append(r)
        return dict(sorted(out.items(), key=lambda kv: (_method_rank(kv[0][0]), _acq_rank(kv[0][1]), kv[0][2])))

    @staticmethod
    def _series_label(skey: tuple) -> str:
        m, a, others = skey
        return f"{_METHOD_NAMES.get(m, m)} / {a}" + (f" · {_factor_label(others)}" if others else "")

    def scaling_m(self) -> tuple[str | None, str | None]:
        by_method = defaultdict(set)
        for r in self.runs:
            by_method[r.method].add(r.num_samples)
        if not any(len(v) > 1 for v in by_method.values()):
            return None, "Scaling in M (`scaling_m.png`): skipped — no method has runs with different numbers of samples M."
        series = self._by_series(self.runs, lambda r: (r.method, r.acquisition), lambda r: r.num_samples, ("num_samples",))
        self._series_plot("scaling_m", "Runtime and final log-likelihood vs number of samples M (mean, 95 % CI)", "M", series,
                          [("total_s", "total run time (s)"), ("final_test_loglik", "final test log-likelihood")],
                          lambda v, rs: float(v or 0), self._series_label, integer_x=True)
        return "\n".join(["## Scaling with the number of samples M", "",
                          "M = models sampled per acquisition and prediction (ensemble: members).", "",
                          "![scaling in M](figures/scaling_m.png)", "", f"Data: {self.link('scaling_m.csv')}."]), None

    def scaling_params(self) -> tuple[str | None, str | None]:
        by_method = defaultdict(set)
        for r in self.runs:
            by_method[r.method].add(tuple(r.config.get("hidden", ())))
        if not any(len(v) > 1 for v in by_method.values()):
            return None, "Scaling in network size (`scaling_params.png`): skipped — no method has runs with different hidden layer sizes."
        series = self._by_series(self.runs, lambda r: (r.method, r.acquisition), lambda r: tuple(r.config.get("hidden", ())), ("hidden",))
        self._series_plot("scaling_params", "Runtime and final log-likelihood vs number of network parameters (mean, 95 % CI)",
                          "parameters |θ|", series, [("total_s", "total run time (s)"), ("final_test_loglik", "final test log-likelihood")],
                          lambda v, rs: float(np.mean([r.summary.get("num_params", np.nan) for r in rs])), self._series_label, integer_x=False)
        return "\n".join(["## Scaling with the network size", "",
                          "Points are hidden-layer configurations (column `setting` in the data), placed at their number of parameters |θ|.", "",
                          "![scaling in parameters](figures/scaling_params.png)", "", f"Data: {self.link('scaling_params.csv')}."]), None

    def subspace_ablation(self) -> tuple[str | None, str | None]:
        ekf = [r for r in self.runs if r.method == "ekf"]
        combos = {(int(r.config.get("subspace_dim", 0)), r.config.get("subspace")) for r in ekf}
        if len({d for d, _ in combos}) < 2 and len({s for _, s in combos}) < 2:
            return None, "Subspace ablation (`subspace_ablation.png`): skipped — the EKF runs do not vary the subspace dimension or construction."
        series = self._by_series(ekf, lambda r: (r.config.get("subspace"), r.acquisition), lambda r: int(r.config["subspace_dim"]),
                                 ("subspace_dim", "subspace"))
        self._series_plot("subspace_ablation", "PreferenceEKF subspace ablation: dimension × construction (mean, 95 % CI)",
                          "subspace dimension d", series,
                          [("normalised_auc", "normalised AUC of test log-lik"), ("final_test_loglik", "final test log-likelihood")],
                          lambda v, rs: float(v), lambda k: f"{k[0]} / {k[1]}" + (f" · {_factor_label(k[2])}" if k[2] else ""),
                          integer_x=True)
        return "\n".join(["## Subspace ablation (PreferenceEKF)", "",
                          "Lines: subspace construction (SVD of SGD iterates, or random projection) and acquisition.", "",
                          "![subspace ablation](figures/subspace_ablation.png)", "", f"Data: {self.link('subspace_ablation.csv')}."]), None


def normalized_auc_runs(rs: Sequence[RunRecord]) -> np.ndarray:
    """Normalised AUC of each run's test log-likelihood curve (NaN steps dropped)."""
    out = []
    for r in rs:
        c = r.curve()
        c = c[~np.isnan(c)]
        out.append(float(normalized_auc(c)) if c.size else np.nan)
    return np.asarray(out, np.float64)


def _kv(d: dict[str, Any]) -> str:
    return ", ".join(f"`{k}={json.dumps(v) if not isinstance(v, str) else v}`" for k, v in d.items())


def _run_date(r: RunRecord) -> str:
    return str(r.summary.get("environment", {}).get("date", "?"))[:10]


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None
