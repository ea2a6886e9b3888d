"""SOAR: why arg-max active querying ends below chance on one task, and what a stochastic
selection rule changes.

    python benchmarks/soar_active_bias.py                 # both SOAR tasks, both test splits, 5 seeds, B = 60
    python benchmarks/soar_active_bias.py --no-ekf        # reference model only (seconds)
    python benchmarks/soar_active_bias.py --quick         # 2 seeds, B = 10, to check the script

Both test splits (``--test-split pairs``, the paper's held-out test queries and the
default; ``trajectories``, held-out trajectories). Two learners on exactly the pools,
warm-up and test pairs ``prefekf run`` builds (same split for the same seed):

1. A *reference* that needs no neural network: Bayesian logistic regression on the
   trajectory-mean normalised state (the BT model of a linear reward r(s) = w·s, since
   R(τ)/100 = w·mean(s)), prior N(0, I), Laplace posterior by float64 Newton, M = 100
   posterior draws, the same InfoGain estimator. Queried by arg-max, by power selection
   (∝ score) or at random. Its full-data MAP (all training pairs) gives the ceiling a
   linear reward reaches on the test pairs, and marks the pool pairs that even the
   ceiling model gets wrong ("ambiguous"): the fraction of asked pairs that are
   ambiguous shows where each rule spends its labels.
2. PreferenceEKF with the defaults, ``--selection argmax`` (the paper), ``--selection
   power`` and random querying.

Writes benchmarks/results/soar-<date>.json and prints the tables. Uses ``common.py``
beside it (a sibling import).
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

import numpy as np

from common import Results

HERE = Path(__file__).resolve().parent
SOAR_ROOT = HERE.parents[1] / "shared" / "data" / "soar"
TASKS = {
    "eggplant": "scene_02_eggplant_wooden_bowl/put_the_purple_eggplant_in_the_brown_bowl",
    "drawer": "scene_05_drawer/close_the_drawer",
}
RULES = ("argmax", "power", "random")
SPLITS = ("pairs", "trajectories")


def _mean_features(task, qs) -> np.ndarray:
    """Trajectory-mean normalised state of slot a minus slot b: ``[n, D]``."""
    s = task.states
    mean = lambda st, ln: np.stack([s[a : a + n].mean(0) for a, n in zip(st, ln)]).astype(np.float64)
    return mean(qs.a_start, qs.a_len) - mean(qs.b_start, qs.b_len)


def _fit(x, y, prior_var):
    """MAP and Laplace covariance of logistic regression, prior N(0, prior_var·I) (Newton)."""
    w = np.zeros(x.shape[1])
    for _ in range(50):
        p = 1.0 / (1.0 + np.exp(-(x @ w)))
        g = x.T @ (p - y) + w / prior_var
        h = (x * (p * (1 - p))[:, None]).T @ x + np.eye(x.shape[1]) / prior_var
        step = np.linalg.solve(h, g)
        w = w - step
        if np.max(np.abs(step)) < 1e-10:
            break
    p = 1.0 / (1.0 + np.exp(-(x @ w)))
    h = (x * (p * (1 - p))[:, None]).T @ x + np.eye(x.shape[1]) / prior_var
    return w, np.linalg.inv(h)


def _bits(p):
    p = np.clip(p, 1e-12, 1 - 1e-12)
    return -(p * np.log2(p) + (1 - p) * np.log2(1 - p))


def _test_ll(w, cov, xt, yt, rng, m=500):
    draws = rng.multivariate_normal(w, cov, m)
    p = np.clip((1.0 / (1.0 + np.exp(-(xt @ draws.T)))).mean(1), 1e-7, 1 - 1e-7)
    return float(np.mean(yt * np.log(p) + (1 - yt) * np.log(1 - p))), float(np.mean((p > 0.5) == (yt > 0.5)))


def reference(task, budget: int, seed: int, prior_var: float = 1.0, m: int = 100) -> dict:
    xp, yp = _mean_features(task, task.pool), task.pool_y.astype(np.float64)
    xt, yt = _mean_features(task, task.test), task.test_y.astype(np.float64)
    xw, yw = _mean_features(task, task.warmup), task.warmup_y.astype(np.float64)
    w_all, c_all = _fit(xp, yp, prior_var)
    ambiguous = (xp @ w_all) * (2 * yp - 1) < 0
    out = {"ceiling": dict(zip(("test_loglik", "test_acc"), _test_ll(w_all, c_all, xt, yt, np.random.default_rng(seed)))),
           "pool_ambiguous": float(ambiguous.mean())}
    for r_i, rule in enumerate(RULES):
        rng = np.random.default_rng([seed, r_i])
        x, y, asked = list(xw), list(yw), np.zeros(yp.size, bool)
        for _ in range(budget):
            w, c = _fit(np.asarray(x), np.asarray(y), prior_var)
            if rule == "random":
                i = int(rng.choice(np.flatnonzero(~asked)))
            else:
                probs = 1.0 / (1.0 + np.exp(-(xp @ rng.multivariate_normal(w, c, m).T)))
                score = _bits(probs.mean(1)) - _bits(probs).mean(1)
                if rule == "argmax":
                    i = int(np.argmax(np.where(asked, -np.inf, score)))
                else:  # Gumbel-max draw ∝ score, as prefekf.maths.scoring.acquisition.select_power
                    logit = np.where(asked | (score <= 0), -np.inf, np.log(np.maximum(score, 1e-300)))
                    i = int(np.argmax(logit + rng.gumbel(size=score.size)))
            asked[i] = True
            x.append(xp[i])
            y.append(yp[i])
        w, c = _fit(np.asarray(x), np.asarray(y), prior_var)
        ll, acc = _test_ll(w, c, xt, yt, rng)
        out[rule] = {"test_loglik": ll, "test_acc": acc, "asked_ambiguous": float(ambiguous[asked].mean())}
    return out


def ekf(task_dir: str, split: str, budget: int, seed: int) -> dict:
    import prefekf

    out = {}
    for rule in RULES:
        cfg = prefekf.RunConfig(dataset=task_dir, budget=budget, seed=seed, test_split=split,
                                acquisition="random" if rule == "random" else "infogain",
                                selection="argmax" if rule == "random" else rule,
                                option_defaults="paper")  # measured with the paper's fixed subspace
        t0 = time.perf_counter()
        res = prefekf.run(cfg)
        out[rule] = {"test_loglik": float(res.final["test_loglik"]), "test_acc": float(res.final["test_acc"]),
                     "warmup_loglik": float(res.rows[0]["test_loglik"]), "wall_s": time.perf_counter() - t0}
    return out


def one(name: str, split: str, seed: int, budget: int, with_ekf: bool) -> dict:
    """Reference (and EKF) results for one task, split and seed; runs in a worker process."""
    import logging

    logging.getLogger("prefekf").setLevel(logging.ERROR)  # "only N pairs available" warnings
    from prefekf import RunConfig
    from prefekf import prepare_task

    task_dir = str(SOAR_ROOT / TASKS[name])
    task = prepare_task(RunConfig(dataset=task_dir, seed=seed, test_split=split))
    row = {"task": name, "split": split, "seed": seed, "test_size": task.test.size, "pool_size": task.pool.size,
           "reference": reference(task, budget, seed)}
    if with_ekf:
        row["ekf"] = ekf(task_dir, split, budget, seed)
    return row


def _summary(values) -> str:
    v = np.asarray(values, np.float64)
    return f"{v.mean():+.3f} ± {v.std(ddof=1) if v.size > 1 else 0.0:.3f}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--budget", type=int, default=60)
    ap.add_argument("--no-ekf", action="store_true", help="reference model only")
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--jobs", type=int, default=2, help="worker processes")
    args = ap.parse_args()
    if args.quick:
        args.seeds, args.budget = 2, 10
    if not SOAR_ROOT.is_dir():
        raise SystemExit(f"{SOAR_ROOT}: SOAR data not found (this benchmark needs ../shared/data/soar)")

    out = Results("soar", quick=args.quick)
    results = out.data
    results |= {"budget": args.budget, "seeds": args.seeds, "rows": []}
    jobs = [(name, split, seed) for name in TASKS for split in SPLITS for seed in range(args.seeds)]
    ctx = multiprocessing.get_context("spawn")  # fresh JAX per worker
    with ProcessPoolExecutor(max_workers=args.jobs, mp_context=ctx) as pool:
        futures = {pool.submit(one, *j, args.budget, not args.no_ekf): j for j in jobs}
        for f in as_completed(futures):
            row = f.result()
            results["rows"].append(row)
            print(json.dumps(row, default=float), flush=True)

    print(f"\nFinal test log-likelihood after {args.budget} labels (mean ± sd over {args.seeds} seeds; chance −0.693)\n")
    print("| task | test split | learner | arg-max InfoGain | power InfoGain | random | asked ambiguous (arg-max / power / random) |")
    print("|---|---|---|---|---|---|---|")
    for name in TASKS:
        for split in SPLITS:
            rows = sorted((r for r in results["rows"] if r["task"] == name and r["split"] == split), key=lambda r: r["seed"])
            head = f"| {name} | {split} ({rows[0]['test_size']} pairs) |"
            ref = [r["reference"] for r in rows]
            amb = " / ".join(f"{np.mean([x[rule]['asked_ambiguous'] for x in ref]):.2f}" for rule in RULES)
            if "ekf" in rows[0]:
                e = [r["ekf"] for r in rows]
                print(f"{head} PreferenceEKF | " + " | ".join(_summary([x[r]["test_loglik"] for x in e]) for r in RULES) + " | |")
            print(f"{head} linear reference | " + " | ".join(_summary([x[r]["test_loglik"] for x in ref]) for r in RULES)
                  + f" | {amb} (pool {np.mean([x['pool_ambiguous'] for x in ref]):.2f}) |")
            print(f"{head} linear ceiling (all pool pairs) | {_summary([x['ceiling']['test_loglik'] for x in ref])} | | | |")
    print(f"\nwrote {out.save()}")


if __name__ == "__main__":
    main()
