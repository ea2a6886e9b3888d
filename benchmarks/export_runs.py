"""One CSV row per complete reward-learning run of a sweep folder: the numbers its report
pools, kept small enough to commit next to the report when the run directories are not.

    python benchmarks/export_runs.py RESULTS_DIR OUT.csv

Columns: task, method, acquisition, seed, the test log-likelihood after the warm-up (step
0) and after the last label, the normalised AUC of the test log-likelihood curve
(``common.run_scores``, as the report computes it), and the run's total
seconds. Uses ``common.py`` beside it (a sibling import). Runs of several sweeps exported this way can be pooled again later (the report's
one-sided bootstrap tests need per-run values, not per-task means).
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

from common import run_scores

from prefekf.experiments.report import load_results

COLUMNS = ("task", "method", "acquisition", "seed", "warmup_test_loglik", "final_test_loglik", "auc", "total_s")


def export_rows(folder: Path) -> list[dict]:
    """The rows of :data:`COLUMNS`, sorted by task, method, acquisition and seed."""
    rows = []
    for r in load_results(folder):
        final, auc = run_scores(r)
        rows.append({"task": r.task, "method": r.method, "acquisition": r.acquisition, "seed": r.seed,
                     "warmup_test_loglik": round(float(r.curve("test_loglik")[0]), 6), "final_test_loglik": round(final, 6),
                     "auc": round(auc, 6),
                     "total_s": round(float(r.summary.get("timing", {}).get("total_s", float("nan"))), 1)})
    return sorted(rows, key=lambda d: (d["task"], d["method"], d["acquisition"], d["seed"]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("results_dir", type=Path)
    ap.add_argument("out", type=Path)
    args = ap.parse_args()
    rows = export_rows(args.results_dir)
    if not rows:
        raise SystemExit(f"{args.results_dir}: no complete reward-learning runs")
    with args.out.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=COLUMNS)
        w.writeheader()
        w.writerows(rows)
    print(f"{len(rows)} runs -> {args.out}")


if __name__ == "__main__":
    main()
