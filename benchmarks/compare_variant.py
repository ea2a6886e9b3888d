"""A PreferenceEKF variant's sweep against a full comparison sweep.

    python benchmarks/compare_variant.py --main RESULTS_DIR --variant VARIANT_DIR \
        --label refit20 [--seeds 0 1 2] [--out FILE.json]

Both folders are ``prefekf sweep`` outputs over the same tasks and seeds (the variant
sweep runs only ``ekf`` with extra method options). Per task: the mean over seeds of the
final test log-likelihood of every method of the main sweep and of the variant, active
and random; then the pooled (tasks × seeds) one-sided bootstrap tests of the active
variant against each active method of the main sweep (final value and normalised AUC,
:func:`prefekf.maths.evaluation.stats.one_sided_bootstrap_test`, :func:`prefekf.maths.evaluation.stats.normalized_auc`).
Only (task, seed) cells the variant has finished count, for every method alike. Uses
``common.py`` beside it (a sibling import).
"""

from __future__ import annotations

import argparse
from collections import defaultdict
from pathlib import Path

import numpy as np

from common import Results, markdown_table, run_scores

from prefekf.experiments.report import RunRecord, load_results
from prefekf.maths.evaluation.stats import one_sided_bootstrap_test


def _runs(folder: Path) -> dict[tuple[str, str, str, int], RunRecord]:
    """(task, method, acquisition, seed) → the complete run of a sweep folder."""
    return {(r.task, r.method, r.acquisition, r.seed): r for r in load_results(folder)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--main", type=Path, required=True)
    ap.add_argument("--variant", type=Path, required=True)
    ap.add_argument("--label", default="variant")
    ap.add_argument("--seeds", type=int, nargs="+", default=None)
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    main_runs, var_runs = _runs(args.main), _runs(args.variant)
    cells = sorted({(t, s) for (t, m, a, s) in var_runs if m == "ekf" and (args.seeds is None or s in args.seeds)})
    methods = sorted({m for (_, m, _, _) in main_runs})
    label = f"ekf+{args.label}"
    vals: dict[tuple[str, str, str], list[tuple[float, float]]] = defaultdict(list)
    for task, seed in cells:
        for acq in ("infogain", "random"):
            v = var_runs.get((task, "ekf", acq, seed))
            if v is None or any((task, m, acq, seed) not in main_runs for m in methods):
                continue
            vals[(task, label, acq)].append(run_scores(v))
            for m in methods:
                vals[(task, m, acq)].append(run_scores(main_runs[(task, m, acq, seed)]))
    tasks = sorted({t for t, _ in cells})
    cols = [label, *methods]
    print(f"Final test log-likelihood, mean over seeds (active / random); cells: {len(cells)} (task, seed)\n")
    table = []
    fmt = lambda p: " / ".join("–" if x is None else f"{x:.3f}" for x in p)  # noqa: E731
    for t in tasks:
        row = {"task": t}
        for c in cols:
            row[c] = [float(np.mean([x[0] for x in vals[(t, c, a)]])) if vals[(t, c, a)] else None for a in ("infogain", "random")]
        table.append({**row, "seeds": len(vals[(t, label, "infogain")])})
    print(markdown_table([{**r, **{c: fmt(r[c]) for c in cols}} for r in table],
                         [("task", "task", "s"), *[(c, c, "s") for c in cols], ("seeds", "seeds", "d")]))
    print("\nPooled one-sided bootstrap tests, active variant > active method (final; AUC):\n")
    tests, flat = [], []
    pooled = lambda c, i: np.array([x[i] for t in tasks for x in vals[(t, c, "infogain")]])  # noqa: E731
    for m in methods:
        f = one_sided_bootstrap_test(pooled(label, 0), pooled(m, 0))
        a = one_sided_bootstrap_test(pooled(label, 1), pooled(m, 1))
        tests.append({"vs": m, "final": f._asdict(), "auc": a._asdict()})
        flat.append({"vs": m, "df": f.mean_diff, "pf": f.p_value, "da": a.mean_diff, "pa": a.p_value, "n": f.n_a})
    print(markdown_table(flat, [("vs", "vs", "s"), ("Δ final", "df", "+.3f"), ("p", "pf", ".3f"), ("Δ AUC", "da", "+.3f"),
                                ("p", "pa", ".3f"), ("n", "n", "d")]))
    if args.out is not None:
        res = Results("compare-variant", path=args.out)
        res.data |= {"main": str(args.main), "variant": str(args.variant), "label": label, "table": table, "tests": tests}
        res.save()


if __name__ == "__main__":
    main()
