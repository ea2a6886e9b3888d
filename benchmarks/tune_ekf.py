"""Tuning PreferenceEKF's defaults on tuning data, and the table BENCHMARKS.md shows.

Tuning tasks (not the reported data): the built-in halfcheetah-mixed, hopper-mixed and
walker2d-mixed generated with dataset seed 1, plus the SOAR drawer task. Protocol per run:
PreferenceEKF, active InfoGain and random querying, warm-up 8, B = 60, held-out test pairs,
pool 20,000, test 1,000, M = 100, seeds 0–2. Scores per run: the final test
log-likelihood and the normalised AUC (mean height of the test log-likelihood curve,
trapezoid rule on steps 0, 10, …, 60; see :func:`prefekf.maths.evaluation.stats.normalized_auc`).

Sequential search, one axis at a time from the best setting so far ("best" = highest mean
final test log-likelihood over tasks × seeds × {InfoGain, random}; the AUC is reported
beside it):

    A  SGD learning rate {1e-4, 1e-3, 3e-3, 1e-2} with the paper's V (obs_var 0.07),
       and ``old``: lr 1e-4 with obs_var 0.14 (twice the paper's V)
    B  centred vs uncentred SVD of the iterates (``subspace_center``)
    C  input normalisation: z-score vs z-score clipped at ±5σ (``--normalize clip``)
    D  re-fitting the subspace on all labels every 20 labels (``refit_every=20``,
       ``refit_steps=2000``) vs never, from the best setting of A–C (lr 3e-3), with exact
       and with amortised scoring

Every variant is written out in full (it does not depend on the library's defaults, which
this search changed). Usage (resumable: finished runs are skipped; the results file is
rewritten after every run; one run takes ~2–6 min on a 2-core CPU):

    python benchmarks/tune_ekf.py --report                     # the BENCHMARKS.md table, from the JSON
    nice -n 10 python benchmarks/tune_ekf.py --run A B C D     # run (or resume) stages

Uses ``common.py`` beside it (a sibling import).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from common import markdown_table

RESULTS = Path(__file__).parent / "results" / "tune-20261215.json"
SOAR = Path(os.environ.get("PREFEKF_SOAR_DIR", Path(__file__).resolve().parents[2] / "shared" / "data" / "soar"))
DRAWER = str(SOAR / "scene_05_drawer" / "close_the_drawer")

TUNING = {"halfcheetah@1": ("halfcheetah-mixed", 1), "hopper@1": ("hopper-mixed", 1),
          "walker2d@1": ("walker2d-mixed", 1), "drawer": (DRAWER, 0)}
ACQS = ("infogain", "random")
SEEDS = (0, 1, 2)
GRID = list(range(0, 61, 10))  # AUC steps

#: Stage A's variants, in full. ``normalize`` is a task setting, the rest method options.
PAPER_V = {"obs_var": 0.07}
STAGE_A = {"old": {"obs_var": 0.14, "sgd.learning_rate": 1e-4},
           **{f"lr{lr:g}": {**PAPER_V, "sgd.learning_rate": lr} for lr in (1e-4, 1e-3, 3e-3, 1e-2)}}
_TASK_KEYS = ("normalize", "normalize_clip")
_ACQ_KEYS = ("scoring",)


def run_config(dataset: str, dataset_seed: int, acq: str, seed: int, variant: dict[str, Any]):
    """The RunConfig of one tuning run (dotted option keys nest: ``sgd.learning_rate``)."""
    import prefekf

    flat = {f"task.{k}": v for k, v in variant.items() if k in _TASK_KEYS}
    flat.update({f"acquisition.{k}": v for k, v in variant.items() if k in _ACQ_KEYS})
    flat.update({f"method.options.{k}": v for k, v in variant.items() if k not in _TASK_KEYS + _ACQ_KEYS})
    # refresh_groups 4 (a quarter of the draws refreshed per label; the library's default is 10)
    # in every stage, so that all stages compare like with like
    return prefekf.RunConfig(dataset=dataset, dataset_seed=dataset_seed, method="ekf", acquisition=acq, budget=60,
                             pool_size=20_000, test_size=1_000, warmup=8, test_split="pairs", seed=seed, refresh_groups=4,
                             option_defaults="paper", **flat)  # the variants are spelled out over the paper's options


def one_run(dataset: str, dataset_seed: int, acq: str, seed: int, variant: dict[str, Any]) -> dict[str, Any]:
    import prefekf

    cfg = run_config(dataset, dataset_seed, acq, seed, variant)
    t0, c0 = time.perf_counter(), time.process_time()
    res = prefekf.run(cfg)
    curve = {r["step"]: r["test_loglik"] for r in res.rows if np.isfinite(r["test_loglik"])}
    grid = np.array([curve[s] for s in GRID])
    return {"final": res.summary["final"], "warmup_loglik": res.rows[0]["test_loglik"],
            "auc": float(np.mean((grid[1:] + grid[:-1]) / 2)), "curve": [[s, curve[s]] for s in sorted(curve)],
            "wall_s": time.perf_counter() - t0, "cpu_s": time.process_time() - c0,
            "flip_rate": res.summary["task"].get("label_flip_rate_test"), "config": cfg.to_dict()}


class Store:
    """The results JSON: ``runs["variant|task|acq|seed"]``, ``variants``, ``decisions``."""

    def __init__(self, path: Path):
        self.path = path
        self.data = json.loads(path.read_text()) if path.exists() else {"runs": {}, "decisions": {}, "variants": {}}

    def save(self) -> None:
        tmp = self.path.with_suffix(".tmp")
        tmp.write_text(json.dumps(self.data, indent=1))
        os.replace(tmp, self.path)

    def ensure(self, name: str, variant: dict[str, Any]) -> None:
        self.data.setdefault("variants", {})[name] = variant
        for task, (ds, dseed) in TUNING.items():
            for acq in ACQS:
                for seed in SEEDS:
                    k = f"{name}|{task}|{acq}|{seed}"
                    if k not in self.data["runs"]:
                        self.data["runs"][k] = rec = one_run(ds, dseed, acq, seed, variant)
                        self.save()
                        print(f"{k}: final {rec['final']['test_loglik']:.3f} auc {rec['auc']:.3f} ({rec['wall_s']:.0f} s)", flush=True)

    def values(self, name: str, task: str, acq: str, what: str) -> np.ndarray:
        """``[seed]`` final test log-lik (``what="final"``) or AUC; NaN where missing."""
        out = np.full(len(SEEDS), np.nan)
        for j, seed in enumerate(SEEDS):
            r = self.data["runs"].get(f"{name}|{task}|{acq}|{seed}")
            if r is not None:
                out[j] = r["final"]["test_loglik"] if what == "final" else r[what]
        return out

    def score(self, name: str, what: str = "final") -> float:
        """Mean over acquisitions of the mean over tasks × seeds (NaN-aware)."""
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            return float(np.mean([np.nanmean([self.values(name, t, a, what) for t in TUNING]) for a in ACQS]))

    def complete(self, name: str) -> bool:
        return all(f"{name}|{t}|{a}|{s}" in self.data["runs"] for t in TUNING for a in ACQS for s in SEEDS)


def pick(store: Store, stage: str, names: list[str]) -> str:
    best = max(names, key=store.score)
    store.data.setdefault("decisions", {})[stage] = {"candidates": {n: store.score(n) for n in names}, "best": best}
    store.save()
    return best


def search(store: Store, stages: list[str]) -> None:
    best = "lr0.003"
    if "A" in stages:
        for n, var in STAGE_A.items():
            store.ensure(n, var)
        best = pick(store, "A_lr", [n for n in STAGE_A if n != "old"])
    cur = dict(STAGE_A.get(best) or store.data["variants"][best])
    if "B" in stages:
        store.ensure(f"{best}+center", {**cur, "subspace_center": True})
        best = pick(store, "B_center", [best, f"{best}+center"])
        cur = dict(store.data["variants"][best])
    if "C" in stages:
        store.ensure(f"{best}+clip", {**cur, "normalize": "clip", "normalize_clip": 5.0})
        pick(store, "C_normalize", [best, f"{best}+clip"])
    if "D" in stages:  # C changed nothing measurable; D starts from the shipped defaults (lr 3e-3)
        base = "lr0.003"
        refit = {**store.data["variants"].get(base, STAGE_A[base]), "refit_every": 20, "refit_steps": 2000}
        # the re-fit with exact and with amortised scoring
        store.ensure(f"{base}+refit20", {**refit, "scoring": "exact"})
        store.ensure(f"{base}+refit20+amortised", {**refit, "scoring": "amortised"})
        pick(store, "D_refit", [base, f"{base}+refit20", f"{base}+refit20+amortised"])


def report(store: Store) -> str:
    """Markdown: per variant × acquisition, mean over seeds of the final test log-lik and
    (in brackets) the normalised AUC per task, their means over tasks, and the runs done."""
    rows, ranking = [], []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        for n in store.data.get("variants", {}):
            for acq in ACQS:
                f = [store.values(n, t, acq, "final") for t in TUNING]
                a = [store.values(n, t, acq, "auc") for t in TUNING]
                if np.all(np.isnan(f)):
                    continue
                cells = {t: "–" if np.all(np.isnan(fi)) else f"{np.nanmean(fi):.3f} ({np.nanmean(ai):.3f})"
                         for t, fi, ai in zip(TUNING, f, a)}
                rows.append({"variant": n, "acquisition": acq, **cells, "final": np.nanmean([np.nanmean(x) for x in f]),
                             "auc": np.nanmean([np.nanmean(x) for x in a]), "runs": int(np.sum(np.isfinite(f)))})
        for n in store.data.get("variants", {}):
            if store.complete(n):
                ranking.append({"variant": n, "final": store.score(n), "auc": store.score(n, "auc")})
    table = markdown_table(rows, [("variant", "variant", "s"), ("acquisition", "acquisition", "s"), *[(t, t, "s") for t in TUNING],
                                  ("mean final", "final", ".3f"), ("mean AUC", "auc", ".3f"), ("runs", "runs", "d")])
    rank = markdown_table(ranking, [("variant", "variant", "s"), ("final test log-lik", "final", ".4f"), ("AUC", "auc", ".4f")])
    return (f"{table}\n\nRanking score (mean over InfoGain and random of the mean over tasks × seeds; "
            f"complete variants only):\n\n{rank}")


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--results", type=Path, default=RESULTS, help="results JSON (read, and written by --run)")
    ap.add_argument("--report", action="store_true", help="print the table from the results and exit")
    ap.add_argument("--run", nargs="*", choices=("A", "B", "C", "D"), help="run (or resume) these search stages")
    args = ap.parse_args(argv)
    store = Store(args.results)
    if args.run:
        search(store, args.run)
    print(report(store))


if __name__ == "__main__":
    sys.exit(main())
