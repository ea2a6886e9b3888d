"""Is PreferenceEKF's fixed warm-up subspace what holds it back late in a run?

    python benchmarks/refit_diagnostic.py RESULTS_DIR [--steps 20 40 60] [--out FILE.json] [-o KEY=VALUE]

For every finished PreferenceEKF run under ``RESULTS_DIR/runs`` (a ``prefekf sweep``
folder), rebuild the run's task from its config.json (same seed, so the same pool,
warm-up and test pairs), take the warm-up pairs plus the first k pairs the run asked
(its ``query_index`` column, with the oracle's labels) and *re-initialise* the EKF on all
of them: the SGD warm-up and the subspace now come from 8 + k labels, the belief is the
prior around the new θ*. Its test log-likelihood is what an EKF that re-fitted its
subspace at step k (and filtered nothing after) would report. Printed next to the run's
own value at step k and, where the sweep has them, the same-seed Dropout and PreferenceEKF
runs of the other acquisition. Nothing is trained or filtered beyond the library's own
``init`` and ``evaluate`` steps; the asked pairs are the run's, so label selection is held
fixed and only the subspace differs. Uses ``common.py`` beside it (a sibling import).
"""

from __future__ import annotations

import argparse
import json
import time
from collections import defaultdict
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from common import Results, markdown_table
from prefekf.data.datasets import load_dataset
from prefekf.experiments.report import RunRecord, load_results
from prefekf.learning.loop import build_method, make_steps, pass_keys, step_keys
from prefekf.maths.evaluation.metrics import evaluate
from prefekf.maths.reward_model import LabelledPairs
from prefekf.learning.task import prepare_task


def _refit_loglik(run: RunRecord, ks: list[int], datasets: dict, overrides: dict) -> dict[int, float]:
    # only the re-fit changes; the run's own value and its asked pairs stay as recorded
    config = run.config.replace(**overrides) if overrides else run.config
    key_ds = (config.task.dataset, config.task.dataset_seed)
    if key_ds not in datasets:
        datasets[key_ds] = load_dataset(config.task.dataset, seed=config.task.dataset_seed)
    task = prepare_task(config, datasets[key_ds])
    model, method = build_method(config, task.states.shape[-1], task.max_len)
    steps = make_steps(config, task, model, method)
    k_init, keys = step_keys(config)
    asked = [int(r["query_index"]) for r in run.rows[1:]]
    warm = task.pairs(task.warmup, task.warmup_y)
    out = {}
    for k in ks:
        idx = np.asarray(asked[:k], np.int64)
        extra = task.pairs(task.pool.take(idx), task.pool_y[idx])
        both = LabelledPairs(*[jnp.asarray(np.concatenate([a, b])) for a, b in zip(warm, extra)])
        belief = jax.jit(steps.init)(k_init, both)
        p = jax.jit(steps.evaluate)(pass_keys(keys, k)[0], belief)
        out[k] = float(evaluate(np.asarray(p, np.float64), task.test_y)["test_loglik"])
    return out


def _curve(run: RunRecord) -> dict[int, float]:
    return {int(r["step"]): float(r["test_loglik"]) for r in run.rows}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("results", type=Path)
    ap.add_argument("--steps", type=int, nargs="+", default=[20, 40, 60])
    ap.add_argument("--acquisitions", nargs="+", default=["infogain"])
    ap.add_argument("--seeds", type=int, nargs="+", default=None)
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("-o", "--override", action="append", default=[],
                    help="KEY=VALUE for the re-fit only, e.g. method.options.sgd.num_steps=2000 (VALUE parsed as JSON)")
    args = ap.parse_args()
    overrides = {}
    for item in args.override:
        k, v = item.split("=", 1)
        try:
            overrides[k] = json.loads(v)
        except json.JSONDecodeError:
            overrides[k] = v
    by = defaultdict(dict)  # (task, seed) -> {"method/acq": run}
    for r in load_results(args.results):
        by[(r.task, r.seed)][f"{r.method}/{r.acquisition}"] = r
    datasets: dict = {}
    table = []
    t0 = time.time()
    for (task, seed), found in sorted(by.items()):
        if args.seeds is not None and seed not in args.seeds:
            continue
        for acq in args.acquisitions:
            run = found.get(f"ekf/{acq}")
            if run is None:
                continue
            refit = _refit_loglik(run, args.steps, datasets, overrides)
            own = _curve(run)
            drop_run = found.get(f"dropout/{acq}")
            drop = _curve(drop_run) if drop_run else {}
            for k in args.steps:
                table.append({"task": task, "seed": seed, "acquisition": acq, "step": k, "ekf": own.get(k),
                              "ekf_refit": refit[k], "dropout": drop.get(k)})
            print(f"{task} seed {seed} {acq}: " + " | ".join(
                f"k={k}: ekf {own.get(k, float('nan')):.3f} refit {refit[k]:.3f} dropout {drop.get(k, float('nan')):.3f}"
                for k in args.steps), flush=True)
    print(f"\nmean over seeds ({time.time() - t0:.0f} s)\n")
    groups = defaultdict(list)
    for row in table:
        groups[(row["task"], row["acquisition"], row["step"])].append(row)
    means = [{"task": task, "acquisition": acq, "step": k, "runs": len(rows),
              **{c: np.mean([r[c] for r in rows if r[c] is not None]) for c in ("ekf", "ekf_refit", "dropout")}}
             for (task, acq, k), rows in sorted(groups.items())]
    print(markdown_table(means, [("task", "task", "s"), ("acquisition", "acquisition", "s"), ("step", "step", "d"),
                                 ("EKF", "ekf", ".3f"), ("EKF re-fitted at the step", "ekf_refit", ".3f"),
                                 ("Dropout", "dropout", ".3f"), ("runs", "runs", "d")]))
    if args.out is not None:
        res = Results("refit-diagnostic", path=args.out)
        res.data |= {"results": str(args.results), "overrides": overrides, "rows": table}
        res.save()


if __name__ == "__main__":
    main()
