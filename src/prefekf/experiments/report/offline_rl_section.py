"""The report section for offline-RL run directories (tables from :mod:`.offline_rl`):
return curves, final scores against GT and Zero, bootstrap tests, rliable aggregates."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from ...common.extras import MissingExtraError
from .offline_rl import WINDOW, curves, final_scores, load_offline_rl, rliable_aggregates, tests

__all__ = ["offline_rl_section", "offline_rl_header"]


def _colors(groups: list[str]) -> dict[str, Any]:
    import matplotlib.pyplot as plt

    cmap = plt.get_cmap("tab10")
    fixed = {"GT": "black", "Zero": "0.55"}
    others = [g for g in groups if g not in fixed]
    return {**fixed, **{g: cmap(i % 10) for i, g in enumerate(others)}}


def _plot_curves(r: Any, rows: list[dict[str, Any]]) -> None:
    import matplotlib.pyplot as plt

    tasks = sorted({x["task"] for x in rows})
    groups = list(dict.fromkeys(x["group"] for x in rows))
    col = _colors(groups)
    fig, axes = plt.subplots(1, len(tasks), figsize=(5.5 * len(tasks), 4.2), squeeze=False)
    for ax, task in zip(axes.ravel(), tasks):
        for g in groups:
            pts = sorted((x for x in rows if x["task"] == task and x["group"] == g), key=lambda x: x["step"])
            if not pts:
                continue
            s = np.asarray([p["step"] for p in pts])
            ls = "--" if g.endswith("/ random") or g == "Zero" else "-"
            ax.plot(s, [p["mean"] for p in pts], label=g, color=col[g], ls=ls, lw=1.4)
            ax.fill_between(s, [p["ci_low"] for p in pts], [p["ci_high"] for p in pts], color=col[g], alpha=0.15, lw=0)
        ax.set_title(task, fontsize=9)
        ax.set_xlabel("IQL steps")
        ax.set_ylabel(f"normalised score (moving average of {WINDOW} evaluations)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    r.save(fig, "offline_rl_curves")


def _plot_rliable(r: Any, rows: list[dict[str, Any]], profiles: dict[str, Any]) -> None:
    import matplotlib.pyplot as plt

    col = _colors([x["group"] for x in rows])
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(11, 4.2))
    for i, x in enumerate(rows):
        a1.plot([x["iqm_low"], x["iqm_high"]], [i, i], color=col[x["group"]], lw=6, alpha=0.5, solid_capstyle="butt")
        a1.plot([x["iqm"]], [i], "|", color="black", ms=14)
    a1.set_yticks(range(len(rows)), [x["group"] for x in rows], fontsize=8)
    a1.set_xlabel("IQM of normalised score / 100 (95 % stratified bootstrap CI)")
    a1.grid(alpha=0.3, axis="x")
    tau = np.asarray(profiles["tau"])
    for x in rows:
        p = profiles[x["group"]]
        a2.plot(tau, p["fraction"], label=x["group"], color=col[x["group"]])
        a2.fill_between(tau, p["low"], p["high"], color=col[x["group"]], alpha=0.15, lw=0)
    a2.set_xlabel("normalised score / 100 (τ)")
    a2.set_ylabel("fraction of runs with score > τ")
    a2.grid(alpha=0.3)
    a2.legend(fontsize=7)
    r.save(fig, "offline_rl_rliable")


def _fmt(x: Any, digits: int = 1) -> str:
    return "–" if x is None or (isinstance(x, float) and not math.isfinite(x)) else f"{x:.{digits}f}"


def offline_rl_header(r: Any) -> str:
    """A short header for a folder that holds only offline-RL runs."""
    import time

    return "\n".join(["# prefekf offline-RL report", "", f"Generated {time.strftime('%Y-%m-%d %H:%M:%S %Z')} from `{r.root}`."])


def offline_rl_section(r: Any) -> str | None:
    """The section, or None when RESULTS_DIR holds no offline-RL run."""
    from .render import _link, _p, md_table, write_csv

    recs = load_offline_rl(r.root)
    if not recs:
        return None
    cur, fin, tst = curves(recs, r.est), final_scores(recs, r.est), tests(recs, r.est)
    write_csv(r.fig / "offline_rl_curves.csv", cur)
    write_csv(r.tab / "offline_rl_final.csv", fin)
    write_csv(r.tab / "offline_rl_tests.csv", tst)
    _plot_curves(r, cur)
    table = md_table(["task", "reward", "n", f"final score (MA {WINDOW}) [95 % CI]", "− GT", "GT − Zero gap recovered", "steps"],
                     [[x["task"], x["group"], x["n"], f"{_fmt(x['final_mean'])} [{_fmt(x['ci_low'])}, {_fmt(x['ci_high'])}]",
                       _fmt(x["minus_gt"]), _fmt(x["gap_recovered"], 2), x["steps"]] for x in fin])
    (r.tab / "offline_rl_final.md").write_text(table + "\n")
    ttab = md_table(["task", "H1", "n (A / B)", "mean diff", "p-value", "Cohen's d", "95 % CI"],
                    [[x["task"], f"{x['group_a']} > {x['group_b']}", f"{x['n_a']} / {x['n_b']}", _fmt(x["mean_diff"]),
                      _p(x["p_value"], r.est.n_resamples), f"{x['cohens_d']:.2f}", f"({_fmt(x['ci95_lower'])}, ∞)"] for x in tst])
    lines = ["## Offline RL on learned rewards", "",
             "IQL (paper settings) trained on each reward and evaluated in the dataset's environment. Score: normalised "
             "(100 = the generator's best controller, 0 = uniform random actions), smoothed by a trailing moving average of "
             f"the last {WINDOW} evaluations; *GT* = the dataset's true reward, *Zero* = all-zero reward (close to behaviour "
             "cloning), both through the same z-score + clip transform as the learned rewards. Bands and intervals: 95 % "
             "percentile bootstrap over seeds.", "", "![offline-RL return curves](figures/offline_rl_curves.png)", "", table, "",
             "One-sided bootstrap tests on the final scores:", "", ttab if tst else "_No pairs to test._", ""]
    try:
        rows, profiles = rliable_aggregates(recs, min(r.est.n_resamples, 5000), r.est.seed)
    except MissingExtraError as e:
        rows, profiles = [], {}
        lines += [f"_rliable aggregates skipped: {e}._", ""]
    if rows:
        write_csv(r.tab / "offline_rl_rliable.csv", rows)
        _plot_rliable(r, rows, profiles)
        lines += ["rliable aggregates over tasks × seeds (final score / 100; IQM = interquartile mean; 95 % stratified "
                  "bootstrap CIs; performance profile = fraction of runs above τ):", "",
                  md_table(["reward", "runs × tasks", "IQM [95 % CI]", "mean [95 % CI]"],
                           [[x["group"], f"{x['runs']} × {x['tasks']}", f"{x['iqm']:.3f} [{x['iqm_low']:.3f}, {x['iqm_high']:.3f}]",
                             f"{x['mean']:.3f} [{x['mean_low']:.3f}, {x['mean_high']:.3f}]"] for x in rows]), "",
                  "![rliable IQM and performance profiles](figures/offline_rl_rliable.png)", ""]
    lines.append(f"Data: {_link('offline_rl_curves.csv')}, {_link('offline_rl_final.csv', 'tables')}, "
                 f"{_link('offline_rl_tests.csv', 'tables')}" + (f", {_link('offline_rl_rliable.csv', 'tables')}." if rows else "."))
    return "\n".join(lines)
