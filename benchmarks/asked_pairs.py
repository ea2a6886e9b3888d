"""How ambiguous the pairs a sweep's runs asked were: for each (task, method, acquisition),
the share of asked pairs whose two segments have the same true return (a tie: the β = 7
oracle's p(a ≻ b) is exactly ½, so the label is a coin flip whatever the reward model), the
median abs(p − ½) of the asked pairs, and the same two numbers for the whole pool the runs
chose from. On the sparse Maze2D tasks most segments return 0, so ties are common; this
measures whether InfoGain spends its budget on them (BENCHMARKS.md, "Maze2D").

    python benchmarks/asked_pairs.py RESULTS_DIR [--tasks maze2d-umaze ...] [--out FILE.json]

Rebuilds each run's pool from its recorded config (``prepare_task``: deterministic in the
run's seed, the same pool the run scored) and reads the asked pairs from the run's
``query_index`` column. Prints a markdown table.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from collections import defaultdict
from pathlib import Path

import numpy as np

from common import markdown_table

from prefekf.data.oracles import make_annotator, segment_true_returns
from prefekf.data.pairs import QuerySet
from prefekf.experiments.report import load_results
from prefekf.learning.task import prepare_task


def pool_ambiguity(config) -> tuple[np.ndarray, np.ndarray]:
    """(tie mask [P], abs(p_oracle − ½) [P]) over a run's pool, with the run's oracle settings."""
    task = prepare_task(config)
    # the run's annotator: its return normalisation is fitted on the warm-up and pool pairs
    oracle = make_annotator(task.dataset, QuerySet.concatenate([task.warmup, task.pool]), beta=config.task.oracle_beta,
                            norm=config.task.oracle_norm).oracle
    ra, rb = segment_true_returns(task.dataset, task.pool)
    return ra == rb, np.abs(oracle.probs(ra, rb) - 0.5)


def collect(folder: Path, tasks: list[str] | None) -> list[dict]:
    """One row per (task, method, acquisition): tie share and median abs(p − ½) of the asked
    pairs (all runs pooled) and of their pools."""
    pools: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    groups: dict[tuple[str, str, str], dict[str, list]] = defaultdict(lambda: defaultdict(list))
    for r in load_results(folder):
        if tasks and r.task not in tasks:
            continue
        cfg = r.config
        # the pool depends on the data and the run's seed, not on the method or the acquisition
        key = json.dumps([dataclasses.asdict(cfg.task), cfg.seed], sort_keys=True, default=str)
        if key not in pools:
            pools[key] = pool_ambiguity(cfg)
        tie, amb = pools[key]
        asked = np.asarray([int(row["query_index"]) for row in r.rows[1:]], np.int64)
        g = groups[(r.task, r.method, r.acquisition)]
        g["tie"].append(tie[asked])
        g["amb"].append(amb[asked])
        g["pool_tie"].append(tie.mean())
        g["pool_amb"].append(np.median(amb))
        g["runs"].append(1)
    rows = []
    for (task, method, acq), g in sorted(groups.items()):
        rows.append({"task": task, "method": method, "acquisition": acq, "runs": len(g["runs"]),
                     "asked_tie_share": float(np.concatenate(g["tie"]).mean()),
                     "asked_median_abs": float(np.median(np.concatenate(g["amb"]))),
                     "pool_tie_share": float(np.mean(g["pool_tie"])), "pool_median_abs": float(np.mean(g["pool_amb"]))})
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("results_dir", type=Path)
    ap.add_argument("--tasks", nargs="*", default=None)
    ap.add_argument("--out", type=Path, default=None, help="also write the rows as JSON")
    args = ap.parse_args()
    rows = collect(args.results_dir, args.tasks)
    print(markdown_table(rows, [("task", "task", "s"), ("method", "method", "s"), ("queries", "acquisition", "s"),
                                ("runs", "runs", "d"), ("asked: tie share", "asked_tie_share", ".2f"),
                                ("asked: median abs(p − ½)", "asked_median_abs", ".3f"),
                                ("pool: tie share", "pool_tie_share", ".2f"),
                                ("pool: median abs(p − ½)", "pool_median_abs", ".3f")]))
    if args.out:
        args.out.write_text(json.dumps(rows, indent=1) + "\n")


if __name__ == "__main__":
    main()
