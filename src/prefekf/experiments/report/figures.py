"""Plot functions: each takes a table from :mod:`.aggregate` and a matplotlib ``Axes``
(in the style of rliable's ``plot_utils``), so figures can be composed and restyled."""

from __future__ import annotations

import math
from typing import Any, Sequence

import numpy as np

from .records import GroupKey

__all__ = ["Style", "plot_curves", "plot_runtime", "plot_reliability", "plot_series", "legend"]

_LINESTYLES = {"infogain": "-", "random": "--", "disagreement": "-.", "entropy": ":"}


class Style:
    """Colour per (method, settings), line style per acquisition, keyed by group label."""

    def __init__(self, keys: Sequence[GroupKey], labels: Sequence[str]):
        import matplotlib.pyplot as plt

        series = list(dict.fromkeys((m, f) for m, _, f in keys))
        cmap = plt.get_cmap("tab10" if len(series) <= 10 else "tab20")
        colors = {s: cmap(i % cmap.N) for i, s in enumerate(series)}
        self.by_label = {lab: {"color": colors[(m, f)], "ls": _LINESTYLES.get(a, (0, (3, 1, 1, 1, 1, 1)))}
                         for (m, a, f), lab in zip(keys, labels)}

    def __call__(self, label: str) -> dict[str, Any]:
        return self.by_label.get(label, {"color": "black", "ls": "-"})


def legend(ax) -> None:
    h, _ = ax.get_legend_handles_labels()
    if h:
        ax.legend(fontsize=7, loc="best", ncol=1 if len(h) <= 8 else 2)


def plot_curves(ax, rows: list[dict[str, Any]], style: Style, *, task: str | None = None) -> None:
    """Mean and 95 % CI band per group over steps (rows of :func:`aggregate.curves`)."""
    groups = dict.fromkeys(r["group"] for r in rows if task is None or r.get("task") == task)
    for g in groups:
        pts = sorted((r for r in rows if r["group"] == g and (task is None or r.get("task") == task)), key=lambda r: r["step"])
        x = np.asarray([r["step"] for r in pts])
        st = style(g)
        ax.plot(x, [r["mean"] for r in pts], label=g, lw=1.4, **st)
        ax.fill_between(x, [r["ci_low"] for r in pts], [r["ci_high"] for r in pts], color=st["color"], alpha=0.15, lw=0)


def plot_runtime(ax, rows: list[dict[str, Any]], style: Style) -> None:
    """Bars of mean total run time ± sd per group (rows of :func:`aggregate.runtime`);
    hatched bars are random querying."""
    x = np.arange(len(rows))
    bars = ax.bar(x, [r["total_s_mean"] for r in rows], yerr=[0 if not math.isfinite(r["total_s_sd"]) else r["total_s_sd"] for r in rows],
                  color=[style(r["group"])["color"] for r in rows], capsize=3, edgecolor="black", lw=0.5)
    for b, r in zip(bars, rows):
        b.set_hatch("//" if r["acquisition"] == "random" else "")
    ax.set_xticks(x, [r["group"] for r in rows], rotation=45, ha="right", fontsize=7)
    ax.set_ylabel("total run time (s)")
    means = [r["total_s_mean"] for r in rows if math.isfinite(r["total_s_mean"]) and r["total_s_mean"] > 0]
    if len(means) > 1 and max(means) > 20 * min(means):
        ax.set_yscale("log")
    ax.grid(alpha=0.3, axis="y")


def plot_reliability(ax, rows: list[dict[str, Any]], style: Style, *, method: str) -> None:
    """Pooled reliability curves of one method's groups (rows of :func:`aggregate.reliability`)."""
    ax.plot([0, 1], [0, 1], color="grey", lw=0.8, ls=":")
    for g in dict.fromkeys(r["group"] for r in rows if r["method"] == method):
        pts = [r for r in rows if r["group"] == g and r["count"] > 0]
        lab = pts[0]["acquisition"] + (f" · {pts[0]['settings']}" if pts and pts[0]["settings"] else "") if pts else g
        ax.plot([r["mean_pred"] for r in pts], [r["freq"] for r in pts], marker="o", ms=3, label=lab, **style(g))
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    ax.set_xlabel("mean predicted P(A ≻ B)")
    ax.set_ylabel("observed frequency")
    ax.grid(alpha=0.3)


def plot_series(ax, rows: list[dict[str, Any]], metric: str, *, xlabel: str, ylabel: str, integer_x: bool) -> None:
    """One line (mean, 95 % CI band) per series over its x points (rows of
    :func:`aggregate.series`), log x axis."""
    from matplotlib.ticker import NullFormatter, ScalarFormatter

    import matplotlib.pyplot as plt

    sel = [r for r in rows if r["metric"] == metric]
    names = list(dict.fromkeys(r["series"] for r in sel))
    cmap = plt.get_cmap("tab10" if len(names) <= 10 else "tab20")
    for i, name in enumerate(names):
        pts = sorted((r for r in sel if r["series"] == name), key=lambda r: r["x"])
        xs = [r["x"] for r in pts]
        acq = pts[0]["series_key"][1] if pts else ""
        ax.plot(xs, [r["mean"] for r in pts], marker="o", color=cmap(i % cmap.N), ls=_LINESTYLES.get(acq, "-"), label=name)
        ax.fill_between(xs, [r["ci_low"] for r in pts], [r["ci_high"] for r in pts], color=cmap(i % cmap.N), alpha=0.15, lw=0)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_xscale("log")
    ax.xaxis.set_minor_formatter(NullFormatter())
    if integer_x:
        ax.set_xticks(sorted({r["x"] for r in sel}))
        ax.xaxis.set_major_formatter(ScalarFormatter())
    ys = [r["mean"] for r in sel if math.isfinite(r["mean"]) and r["mean"] > 0]
    if metric == "total_s" and ys and max(ys) > 20 * min(ys):
        ax.set_yscale("log")
    ax.grid(alpha=0.3)
