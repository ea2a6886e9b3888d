"""The report's per-task section: each task's log-likelihood curves, its final and warm-up
(step 0) test log-likelihood per method, and active PreferenceEKF against the best active
baseline on that task (tables from :func:`.aggregate.per_task_final`). Settings that vary
across the runs (``pool_size``, ``hidden``, …) are columns of these tables, so runs that
differ in them are never shown as one."""

from __future__ import annotations

import math
from typing import Any

from . import aggregate as agg
from .figures import plot_curves
from .records import METHOD_NAMES, comparable, factor_label, fmt_value, method_rank, sort_key

__all__ = ["per_task"]


def _plot(r: Any, tasks: list[str]) -> list[dict[str, Any]]:
    import matplotlib.pyplot as plt

    ncol = min(3, len(tasks))
    nrow = math.ceil(len(tasks) / ncol)
    rows = agg.curves(r.groups, "test_loglik", r.est, by_task=True)
    fig, axes = plt.subplots(nrow, ncol, figsize=(5 * ncol, 3.6 * nrow), squeeze=False)
    for ax, task in zip(axes.ravel(), tasks):
        plot_curves(ax, rows, r.style, task=task)
        ax.set_title(task, fontsize=9)
        ax.set_xlabel("labels")
        ax.set_ylabel("test log-lik")
        ax.grid(alpha=0.3)
    for ax in axes.ravel()[len(tasks):]:
        ax.axis("off")
    h, lab = axes.ravel()[0].get_legend_handles_labels()
    fig.legend(h, lab, loc="lower center", fontsize=7, ncol=min(4, max(1, len(h))), bbox_to_anchor=(0.5, 0.0))
    fig.tight_layout(rect=(0, 0.06 + 0.03 * math.ceil(len(h) / 4), 1, 1))
    fig.savefig(r.fig / "loglik_per_task.png", dpi=110)
    plt.close(fig)
    return rows


def _setting_names(final: list[dict[str, Any]]) -> list[str]:
    """Settings that vary across the runs and are shared by their methods (``pool_size``,
    ``hidden``, …): each gets a column of the per-task tables."""
    return sorted({k for x in final for k, _ in comparable(x["factors"])})


def _row_key(x: dict[str, Any], names: list[str]) -> tuple:
    shared = dict(comparable(x["factors"]))
    return (x["task"], tuple(shared.get(k) for k in names))


def _col_key(x: dict[str, Any]) -> tuple:
    """A column: a method with its own option settings (e.g. the EKF's subspace_dim)."""
    return (x["method"], tuple((k, v) for k, v in x["factors"] if k.startswith("method_options.")))


def _pivot(final: list[dict[str, Any]], tasks: list[str], value: str, acquisitions: list[str]) -> tuple[list[str], list[list[str]]]:
    """Rows = tasks × the varying shared settings (one column each), columns = methods
    (× their own varying options); a cell joins the acquisitions' means (``a / b``)."""
    from .render import num

    names = _setting_names(final)
    cols = sorted({_col_key(x) for x in final}, key=lambda c: (method_rank(c[0]), sort_key(c[1])))
    keys = sorted({_row_key(x, names) for x in final}, key=lambda k: (tasks.index(k[0]), sort_key(k[1])))
    cell = {(_row_key(x, names), _col_key(x), x["acquisition"]): x for x in final}
    body = [[task, *(fmt_value(v) for v in values)]
            + [" / ".join(num(cell[((task, values), c, a)][f"{value}_mean"]) if ((task, values), c, a) in cell else "–"
                          for a in acquisitions) for c in cols]
            for task, values in keys]
    head = ["task", *names] + [METHOD_NAMES.get(m, m) + (f" · {factor_label(f)}" if f else "") for m, f in cols]
    return head, body


def _best_table(best: list[dict[str, Any]]) -> str:
    from .render import md_table, num

    names = sorted({k for x in best for k, _ in x["factors"]})
    rows = [[x["task"], *(fmt_value(dict(x["factors"]).get(k)) for k in names), x["acquisition"], num(x["ekf_final"]),
             METHOD_NAMES.get(x["best_baseline"], x["best_baseline"]), num(x["best_final"]), f"{x['margin']:+.3f}"] for x in best]
    return md_table(["task", *names, "acquisition", "PreferenceEKF", "best baseline", "its final", "margin"], rows)


def _csv_rows(rows: list[dict[str, Any]]) -> tuple[list[dict[str, Any]], list[str]]:
    """The rows for CSV: the raw ``factors`` left out (``settings`` spells them)."""
    columns = [c for c in (rows[0] if rows else {}) if c != "factors"]
    return rows, columns


def per_task(r: Any) -> str:
    from .render import _link, md_table, write_csv

    tasks = sorted({x.task for x in r.runs})
    write_csv(r.fig / "loglik_per_task.csv", _plot(r, tasks))
    final = agg.per_task_final(r.groups, r.est)
    write_csv(r.tab / "per_task_final.csv", *_csv_rows(final))
    lines = ["## Per task", "", "Each task's runs pooled over seeds (mean, 95 % bootstrap CI).", "",
             "![per-task test log-likelihood](figures/loglik_per_task.png)", ""]
    acqs = sorted({x["acquisition"] for x in final}, key=lambda a: (a == "random", a))
    if final:
        head, body = _pivot(final, tasks, "final_test_loglik", acqs)
        lines += [f"Final test log-likelihood, mean over seeds ({' / '.join(acqs)}):", "", md_table(head, body), ""]
        head, body = _pivot(final, tasks, "warmup_test_loglik", acqs[:1])
        lines += ["Test log-likelihood after the warm-up pairs (step 0, before any query; active and random runs of a "
                  "seed share it):", "", md_table(head, body), ""]
    best = agg.ekf_vs_best_baseline(final)
    if best:
        write_csv(r.tab / "ekf_vs_best_baseline.csv", *_csv_rows(best))
        lines += ["Active PreferenceEKF against the best baseline with the same acquisition (and settings), per task (mean "
                  "final test log-likelihood; margin > 0: the EKF is ahead):", "", _best_table(best), ""]
    lines.append(f"Data: {_link('loglik_per_task.csv')}, {_link('per_task_final.csv', 'tables')}"
                 + (f", {_link('ekf_vs_best_baseline.csv', 'tables')}." if best else "."))
    return "\n".join(lines)
