"""Why PreferenceEKF's own InfoGain queries can make it worse than random pairs, and what fixes it.

Runs PreferenceEKF variants with active and random querying on the *tuning* data (the
built-in locomotion tasks generated with dataset seed 1, and SOAR drawer — the one SOAR
task besides eggplant, so it is shared with the reported data), with the B = 60 protocol
of docs/results: warm-up 8, B = 60, held-out test pairs, pool 20,000, test 1,000, M = 100,
seeds 0–2. Besides the test log-likelihood curve every run records what the issue's
hypotheses need: for each asked pair the oracle's p(a ≻ b) (how ambiguous it was; MuJoCo
tasks), the filter's innovation variance S = H Σ Hᵀ + V/2 and predicted probability, the
effective sample size of the amortised draws, and the log-likelihood gain per label.

    python benchmarks/active_querying.py --run base moment epig ...   # resumable
    python benchmarks/active_querying.py --report                      # tables (markdown)

Variants are spelled out in full in :data:`VARIANTS` (settings as ``prefekf run`` flat
names or dotted paths), so they do not depend on the library's defaults.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path
from typing import Any

import numpy as np

RESULTS = Path(os.environ.get("ACTIVE_RESULTS", Path(__file__).parent / "results" / "active-querying.json"))
SOAR = Path(os.environ.get("PREFEKF_SOAR_DIR", Path(__file__).resolve().parents[2] / "shared" / "data" / "soar"))
DRAWER = str(SOAR / "scene_05_drawer" / "close_the_drawer")
TUNING = {"halfcheetah@1": ("halfcheetah-mixed", 1), "hopper@1": ("hopper-mixed", 1), "walker2d@1": ("walker2d-mixed", 1),
          "drawer": (DRAWER, 0)}
SEEDS = (0, 1, 2)
ACQS = ("active", "random")
GRID = list(range(0, 61, 10))

#: name → (the acquisition of the "active" runs, settings shared by active and random runs)
FIXED = {"method.options.obs_noise": "fixed"}
MOMENT = {"method.options.obs_noise": "moment"}
REFIT = {"method.options.refit_every": 20, "method.options.refit_steps": 2000}
#: a cheap re-fit every 10 labels: 300 SGD steps started at the posterior mean
WARM_REFIT = {"method.options.refit_every": 10, "method.options.refit_steps": 300, "method.options.refit_start": "mean"}
VARIANTS: dict[str, tuple[str, dict[str, Any]]] = {
    "base": ("infogain", FIXED),
    "moment": ("infogain", MOMENT),
    "epig": ("epig", FIXED),
    "moment+epig": ("epig", MOMENT),
    "moment+power": ("infogain", {**MOMENT, "selection": "power"}),
    "exact": ("infogain", {**FIXED, "scoring": "exact"}),
    "refit": ("infogain", {**FIXED, **REFIT}),
    "moment+refit": ("infogain", {**MOMENT, **REFIT}),
    "moment+epig+refit": ("epig", {**MOMENT, **REFIT}),
    "moment0.5": ("infogain", {**MOMENT, "method.options.obs_noise_scale": 0.5}),
    "moment0.5+epig": ("epig", {**MOMENT, "method.options.obs_noise_scale": 0.5}),
    "epig64": ("epig", {**FIXED, "epig_targets": 64}),
    "moment+epig64": ("epig", {**MOMENT, "epig_targets": 64}),
    "epigq": ("epig", {**FIXED, "epig_estimator": "quadratic"}),
    "moment+epigq": ("epig", {**MOMENT, "epig_estimator": "quadratic"}),
    "moment+epigq+refit": ("epig", {**MOMENT, **REFIT, "epig_estimator": "quadratic"}),
    "momentW0.2": ("infogain", {**MOMENT, "method.options.prior_var": 0.2}),
    "momentW0.2+epigq": ("epig", {**MOMENT, "method.options.prior_var": 0.2, "epig_estimator": "quadratic"}),
    "energy0.99": ("infogain", {**FIXED, "method.options.subspace_energy": 0.99}),
    "energy0.99+epigq": ("epig", {**FIXED, "method.options.subspace_energy": 0.99, "epig_estimator": "quadratic"}),
    "epigq+power": ("epig", {**FIXED, "epig_estimator": "quadratic", "selection": "power"}),
    "refit+epigq": ("epig", {**FIXED, **REFIT, "epig_estimator": "quadratic"}),
    "warmrefit": ("infogain", {**FIXED, **WARM_REFIT}),
    "warmrefit+epigq": ("epig", {**FIXED, **WARM_REFIT, "epig_estimator": "quadratic"}),
    "shaped": ("infogain", {**FIXED, "method.options.prior_shape": "iterates"}),
    "curvature": ("infogain", {**FIXED, "method.options.prior_curvature": True}),
    "power": ("infogain", {**FIXED, "selection": "power"}),
    "power2": ("infogain", {**FIXED, "selection": "power", "selection_power": 2.0}),
    "power4": ("infogain", {**FIXED, "selection": "power", "selection_power": 4.0}),
    #: the default selection with the cheap warm re-fit, and with the Laplace prior
    "power2+warmrefit": ("infogain", {**FIXED, "selection": "power", "selection_power": 2.0, **WARM_REFIT}),
    "moment+power2": ("infogain", {**MOMENT, "selection": "power", "selection_power": 2.0}),
    "power2+curvature": ("infogain", {**FIXED, "selection": "power", "selection_power": 2.0,
                                      "method.options.prior_curvature": True}),
    #: the default selection with the paper-size re-fit (stage D), with W chosen by the warm-up's
    #: evidence, and with the measurement noise learnt online
    "power2+refit": ("infogain", {**FIXED, "selection": "power", "selection_power": 2.0, **REFIT}),
    "power2+evidence": ("infogain", {**FIXED, "selection": "power", "selection_power": 2.0,
                                     "method.options.prior_var_mode": "evidence"}),
    "power2+vb": ("infogain", {"method.options.obs_noise": "vb", "selection": "power", "selection_power": 2.0}),
    #: against the saw-tooth between re-fits: weaker updates (moment-matched noise), or re-fits twice as often
    "power2+refit+moment": ("infogain", {**MOMENT, "selection": "power", "selection_power": 2.0, **REFIT}),
    "power2+refit10": ("infogain", {**FIXED, "selection": "power", "selection_power": 2.0, **REFIT,
                                    "method.options.refit_every": 10}),
    #: θ*'s output layer as the subspace's last direction: a temperature the filter learns
    "power2+scale": ("infogain", {**FIXED, "selection": "power", "selection_power": 2.0,
                                  "method.options.scale_direction": True, "method.options.scale_layers": "last"}),
}


_ACTIVE_ONLY = ("selection", "selection_power", "epig_targets", "epig_estimator")  # settings a random-query run ignores


def _random_settings(variant: str) -> dict[str, Any]:
    return {k: v for k, v in VARIANTS[variant][1].items() if k not in _ACTIVE_ONLY}


def run_key(variant: str, task: str, acq: str, seed: int) -> str:
    """The results key; a random run is stored once under the first variant with the same
    random-query settings (``epig`` and ``base`` share their random runs)."""
    if acq == "random":
        variant = next(v for v in VARIANTS if _random_settings(v) == _random_settings(variant))
    return f"{variant}|{task}|{acq}|{seed}"


def config_of(variant: str, task: str, acq: str, seed: int):
    import prefekf

    active, settings = VARIANTS[variant]
    dataset, dataset_seed = TUNING[task]
    flat = dict(settings)
    acquisition = active if acq == "active" else "random"
    if acquisition == "random":
        flat.pop("selection", None)
        flat.pop("selection_power", None)
    else:  # spelled out: the library's default selection is PreferenceEKF's power rule now
        flat.setdefault("selection", "argmax")
        flat.setdefault("selection_power", 1.0)
    flat.setdefault("option_defaults", "paper")  # the variants are spelled out over the paper's options
    return prefekf.RunConfig(dataset=dataset, dataset_seed=dataset_seed, method="ekf", acquisition=acquisition, budget=60,
                             pool_size=20_000, test_size=1_000, warmup=8, test_split="pairs", seed=seed, **flat)


def one_run(key: str) -> dict[str, Any]:
    """One run and its diagnostics (in a worker process)."""
    import prefekf
    from prefekf.data.oracles import fit_bt_oracle, segment_true_returns

    variant, task_name, acq, seed = key.split("|")
    cfg = config_of(variant, task_name, acq, int(seed))
    seen: dict[str, Any] = {}
    t0 = time.perf_counter()
    res = prefekf.run(cfg, on_ready=lambda task: seen.setdefault("task", task))
    task = seen["task"]
    rows = res.rows
    curve = [float(r["test_loglik"]) for r in rows]
    asked = [int(r["query_index"]) for r in rows[1:]]
    out: dict[str, Any] = {
        "key": key, "final": curve[-1], "step0": curve[0], "curve": curve, "asked": asked,
        "test_acc": [float(r["test_acc"]) for r in rows], "seconds": time.perf_counter() - t0,
        "innovation_var": [float(r.get("info_innovation_var", math.nan)) for r in rows[1:]],
        "predicted_prob": [float(r.get("info_predicted_prob", math.nan)) for r in rows[1:]],
        "ess": [float(r.get("scoring_ess", math.nan)) for r in rows],
        "labels": [float(r["query_label"]) for r in rows[1:]],
    }
    if task.mode == "segments" and task.dataset.rewards is not None:
        ra, rb = segment_true_returns(task.dataset, task.pool)
        oracle = fit_bt_oracle(ra, rb, beta=cfg.task.oracle_beta, norm=cfg.task.oracle_norm)
        p = oracle.probs(ra, rb)
        out["oracle_p"] = [float(p[i]) for i in asked]
        out["pool_oracle_p_quantiles"] = [float(q) for q in np.quantile(np.abs(p - 0.5), [0.1, 0.25, 0.5, 0.75, 0.9])]
    return out


def load() -> dict[str, Any]:
    return json.loads(RESULTS.read_text()) if RESULTS.exists() else {}


def run_stages(variants: list[str], workers: int) -> None:
    done = load()
    todo = list(dict.fromkeys(run_key(v, t, a, s) for v in variants for t in TUNING for s in SEEDS for a in ACQS))
    todo = [k for k in todo if k not in done]
    print(f"{len(todo)} runs to do", flush=True)
    import multiprocessing as mp

    with ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn")) as ex:
        futs = {ex.submit(one_run, k): k for k in todo}
        for fut in as_completed(futs):
            k = futs[fut]
            try:
                r = fut.result()
            except Exception as e:  # recorded, the search goes on
                print(f"FAILED {k}: {e!r}", flush=True)
                continue
            done = load()
            done[k] = r
            tmp = RESULTS.with_suffix(".tmp")
            tmp.write_text(json.dumps(done))
            os.replace(tmp, RESULTS)
            print(f"{k}: final {r['final']:.3f} ({r['seconds']:.0f} s)", flush=True)


def _auc(curve: list[float]) -> float:
    from prefekf.maths.evaluation.stats import normalized_auc

    return float(normalized_auc(np.asarray(curve)))  # every step, as prefekf report


def report() -> str:
    done = load()
    lines = ["| variant | acq | " + " | ".join(TUNING) + " | mean final | mean AUC | active − random | runs |",
             "|---" * (len(TUNING) + 6) + "|"]
    for v in VARIANTS:
        means = {}
        for acq in ACQS:
            cells, finals, aucs = [], [], []
            for t in TUNING:
                rs = [done.get(run_key(v, t, acq, s)) for s in SEEDS]
                rs = [r for r in rs if r is not None]
                if not rs:
                    cells.append("—")
                    continue
                f = [r["final"] for r in rs]
                a = [_auc(r["curve"]) for r in rs]
                finals += f
                aucs += a
                cells.append(f"{np.mean(f):.3f} ({np.mean(a):.3f})")
            if not finals:
                continue
            means[acq] = (np.mean(finals), len(finals))
            diff = ""
            if acq == "random" and "active" in means and means["active"][1] == len(finals):
                diff = f"{means['active'][0] - np.mean(finals):+.3f}"
            lines.append(f"| {v} | {acq} | " + " | ".join(cells) + f" | {np.mean(finals):.3f} | {np.mean(aucs):.3f} | {diff} | {len(finals)} |")
    lines.append("")
    lines.append(diagnostics(done))
    return "\n".join(lines)


def diagnostics(done: dict[str, Any]) -> str:
    """Per variant and acquisition, pooled over the MuJoCo tuning tasks: the asked pairs'
    ambiguity (median |p_oracle − ½|; share with |p − ½| < 0.1), their median innovation
    variance S, and the ESS of the amortised draws."""
    lines = ["| variant | acq | median abs(p_oracle − ½) asked | share abs(p − ½) < 0.1 | median S | median ESS | steps where LL fell |",
             "|---|---|---|---|---|---|---|"]
    for v in VARIANTS:
        for acq in ACQS:
            rs = [done.get(run_key(v, t, acq, s)) for t in TUNING for s in SEEDS]
            rs = [r for r in rs if r is not None]
            if not rs:
                continue
            amb = np.concatenate([np.abs(np.asarray(r["oracle_p"]) - 0.5) for r in rs if "oracle_p" in r] or [np.array([np.nan])])
            s = np.concatenate([np.asarray(r["innovation_var"]) for r in rs])
            ess = np.concatenate([np.asarray(r["ess"]) for r in rs])
            fell = np.mean([np.mean(np.diff(r["curve"]) < 0) for r in rs])
            lines.append(f"| {v} | {acq} | {np.nanmedian(amb):.3f} | {np.nanmean(amb < 0.1):.2f} | {np.nanmedian(s):.4f} | "
                         f"{np.nanmedian(ess):.0f} | {fell:.2f} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", nargs="*", default=[], help="variants to run (or resume)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--report", action="store_true")
    args = ap.parse_args(argv)
    unknown = [v for v in args.run if v not in VARIANTS]
    if unknown:
        sys.exit(f"unknown variants {unknown}; known: {', '.join(VARIANTS)}")
    if args.run:
        run_stages(args.run, args.workers)
    if args.report or not args.run:
        print(report())


if __name__ == "__main__":
    main()
