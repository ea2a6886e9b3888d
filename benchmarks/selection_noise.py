"""Is arg-max InfoGain with M posterior draws picking pairs by Monte Carlo noise (a winner's
curse over 20,000 candidates)? At a finished run's final belief, score its pool with a
reference estimate from many draws, then redo the run's own estimate (M draws, as the run
scores) with independent keys and look up where each of its arg-max picks ranks under the
reference (BENCHMARKS.md, "Active querying: diagnosis").

    python benchmarks/selection_noise.py RUN_DIR [RUN_DIR ...] [--reference-draws 3000] [--repeats 20]

The reference InfoGain is H(p̄) − mean H(p_m) over all reference draws (accumulated in
chunks of the run's M, float64); ranks are fractions of the pool (0 = the reference's top
pair). Prints a markdown table.

It also asks whether the posterior's uncertainty points at its mistakes: on the run's
held-out test pairs, the Spearman correlation between the reference InfoGain of a pair
and the model's loss on it (−log p̄(y) of its test label under the mean of the draws). A
posterior whose uncertainty tracks its errors has a clearly positive correlation; the
methods can be compared run for run (any method's run directory loads).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import jax
import numpy as np

from common import markdown_table

from prefekf.data.pair_scoring import build_pair_index, make_pair_prob_fn
from prefekf.experiments.runner import load_run
from prefekf.maths.evaluation.reward_metrics import spearman
from prefekf.learning.loop import resolve_beta
from prefekf.learning.task import prepare_task
from prefekf.maths.scoring.acquisition import ACQUISITIONS


def _entropy_bits(p: np.ndarray) -> np.ndarray:
    p = np.clip(p, 1e-12, 1 - 1e-12)
    return -(p * np.log2(p) + (1 - p) * np.log2(1 - p))


def _reference(probs_of, method, state, chunks: int, rows: int) -> tuple[np.ndarray, np.ndarray]:
    """(InfoGain in bits [rows], mean probability [rows]) over ``chunks`` × M draws."""
    m = method.num_samples
    mean_p, mean_h = np.zeros(rows), np.zeros(rows)
    for c in range(chunks):
        p = np.asarray(probs_of(method.sample(jax.random.key(1_000_000 + c), state, m)), np.float64)  # [rows, M]
        mean_p += p.mean(axis=1) / chunks
        mean_h += _entropy_bits(p).mean(axis=1) / chunks
    return _entropy_bits(mean_p) - mean_h, mean_p


def selection_noise(run_dir: Path, reference_draws: int, repeats: int) -> dict:
    """Reference ranks and InfoGain of ``repeats`` M-draw arg-max picks at the run's final
    belief, and the test pairs' InfoGain–loss rank correlation."""
    loaded = load_run(run_dir)
    config, method, state = loaded.config, loaded.method, loaded.state
    task = prepare_task(config)
    beta = resolve_beta(config, task.max_len)
    probs_of = jax.jit(make_pair_prob_fn(loaded.model, build_pair_index(task.states, task.pool, task.dataset.starts), beta=beta))
    test_probs_of = jax.jit(make_pair_prob_fn(loaded.model, build_pair_index(task.states, task.test, task.dataset.starts), beta=beta))
    m = method.num_samples
    chunks = max(1, reference_draws // m)
    reference, _ = _reference(probs_of, method, state, chunks, task.pool.size)
    test_ig, test_p = _reference(test_probs_of, method, state, chunks, task.test.size)
    y = np.asarray(task.test_y, np.float64)
    p_y = np.clip(np.where(y >= 0.5, test_p, 1 - test_p), 1e-12, 1)  # labels are 0 / 1
    test_loss = -np.log(p_y)
    order = np.argsort(-reference)
    rank = np.empty_like(order)
    rank[order] = np.arange(order.size)
    infogain = ACQUISITIONS["infogain"]
    picks = []
    for r in range(repeats):
        key = jax.random.key(r)
        scores = np.asarray(infogain(key, probs_of(method.sample(key, state, m))))
        picks.append(int(np.argmax(scores)))
    picks = np.asarray(picks)
    return {"run": run_dir.name, "task": Path(config.task.dataset).name, "method": config.method.name, "m": m,
            "reference_draws": chunks * m, "test_loss": float(test_loss.mean()),
            "test_ig_loss_spearman": spearman(test_ig, test_loss),
            "pool": int(reference.size), "pick_rank_median": float(np.median(rank[picks]) / reference.size),
            "pick_rank_max": float(rank[picks].max() / reference.size),
            "pick_reference_ig": float(np.median(reference[picks])), "top_reference_ig": float(reference.max()),
            "median_reference_ig": float(np.median(reference))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run_dirs", nargs="+", type=Path)
    ap.add_argument("--reference-draws", type=int, default=3000)
    ap.add_argument("--repeats", type=int, default=20)
    args = ap.parse_args()
    rows = [selection_noise(d, args.reference_draws, args.repeats) for d in args.run_dirs]
    print(markdown_table(rows, [("run", "run", "s"), ("task", "task", "s"), ("method", "method", "s"), ("M", "m", "d"),
                                ("reference draws", "reference_draws", "d"),
                                ("pick's reference rank (median, fraction of pool)", "pick_rank_median", ".5f"),
                                ("worst pick's rank", "pick_rank_max", ".5f"),
                                ("pick's reference InfoGain (bits)", "pick_reference_ig", ".3f"),
                                ("pool's top", "top_reference_ig", ".3f"), ("pool's median", "median_reference_ig", ".3f"),
                                ("test loss", "test_loss", ".3f"),
                                ("test pairs: Spearman(InfoGain, loss)", "test_ig_loss_spearman", "+.3f")]))


if __name__ == "__main__":
    main()
