"""The report's per-task section: each task's log-likelihood curves, its final and warm-up
(step 0) test log-likelihood per method, and active PreferenceEKF against the best active
baseline on that task (tables from :func:`.aggregate.per_task_final`)."""

from __future__ import annotations

import math
from typing import Any

from . import aggregate as agg
from .figures import plot_curves
from .records import METHOD_NAMES, method_rank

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


def _pivot(final: list[dict[str, Any]], tasks: list[str], value: str, acquisitions: list[str]) -> tuple[list[str], list[list[str]]]:
    """Rows = tasks, columns = methods; a cell joins the acquisitions' means (``a / b``)."""
    from .render import num

    plain = [x for x in final if not x["settings"]]
    methods = sorted({x["method"] for x in plain}, key=method_rank)
    cell = {(x["task"], x["method"], x["acquisition"]): x for x in plain}
    body = [[t] + [" / ".join(num(cell[(t, m, a)][f"{value}_mean"]) if (t, m, a) in cell else "–" for a in acquisitions)
                   for m in methods] for t in tasks]
    return ["task"] + [METHOD_NAMES.get(m, m) for m in methods], body


def per_task(r: Any) -> str:
    from .render import _link, md_table, num, write_csv

    tasks = sorted({x.task for x in r.runs})
    write_csv(r.fig / "loglik_per_task.csv", _plot(r, tasks))
    final = agg.per_task_final(r.groups, r.est)
    write_csv(r.tab / "per_task_final.csv", final)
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
        write_csv(r.tab / "ekf_vs_best_baseline.csv", best)
        lines += ["Active PreferenceEKF against the best baseline with the same acquisition, per task (mean final test "
                  "log-likelihood; margin > 0: the EKF is ahead):", "",
                  md_table(["task", "acquisition", "PreferenceEKF", "best baseline", "its final", "margin"],
                           [[x["task"], x["acquisition"], num(x["ekf_final"]), METHOD_NAMES.get(x["best_baseline"], x["best_baseline"]),
                             num(x["best_final"]), f"{x['margin']:+.3f}"] for x in best]), ""]
    lines.append(f"Data: {_link('loglik_per_task.csv')}, {_link('per_task_final.csv', 'tables')}"
                 + (f", {_link('ekf_vs_best_baseline.csv', 'tables')}." if best else "."))
    return "\n".join(lines)
