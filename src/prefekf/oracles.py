"""Synthetic annotators.

- Bradley–Terry oracle (dense rewards): ground-truth segment returns are normalised,
  then y ~ Bernoulli(σ(β (R̃_a − R̃_b))) with β = 7 (SPEC §1). Normalisation is min–max
  to [0, 1] with the minimum and maximum of the *training-pool* segment returns (the
  statistics never see test pairs); test returns use the same affine map. Every query's
  label is drawn once, up front, so it does not depend on which queries get asked.
- Success-vs-failure oracle (SOAR): the successful trajectory is preferred, no noise; the
  labels come with the pairs (see :func:`prefekf.queries.sample_success_failure_pairs`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .datasets.base import TrajectoryDataset
from .queries import QuerySet

__all__ = ["BTOracle", "segment_true_returns", "fit_bt_oracle", "bt_labels", "flip_rate"]


def segment_true_returns(dataset: TrajectoryDataset, qs: QuerySet) -> tuple[np.ndarray, np.ndarray]:
    """Ground-truth returns (float64) of slots a and b."""
    csum = np.concatenate([[0.0], np.cumsum(dataset.rewards, dtype=np.float64)])
    ra = csum[qs.a_start + qs.a_len] - csum[qs.a_start]
    rb = csum[qs.b_start + qs.b_len] - csum[qs.b_start]
    return ra, rb


@dataclass(frozen=True)
class BTOracle:
    """BT annotator with returns mapped by (R − low) / (high − low) before the logit."""

    beta: float = 7.0
    low: float = 0.0
    high: float = 1.0

    def probs(self, ra: np.ndarray, rb: np.ndarray) -> np.ndarray:
        """p(a ≻ b) = σ(β (R̃_a − R̃_b))."""
        scale = self.high - self.low
        z = self.beta * (ra - rb) / scale
        return 1.0 / (1.0 + np.exp(-z))


def fit_bt_oracle(ra: np.ndarray, rb: np.ndarray, beta: float = 7.0) -> BTOracle:
    """Min–max normalisation fitted on (training) segment returns."""
    allr = np.concatenate([ra, rb])
    low, high = float(allr.min()), float(allr.max())
    if not high > low:
        high = low + 1.0  # constant reward: every label is a coin flip
    return BTOracle(beta=beta, low=low, high=high)


def bt_labels(seed: int, probs: np.ndarray) -> np.ndarray:
    """Bernoulli labels for a fixed set of queries (float32 ``[n]``).

    All uniforms are drawn up front from a local Philox generator keyed by ``seed``, one
    per query in a fixed order, so the label of query i is fixed before the loop starts
    and does not depend on which queries get asked, or in what order.
    """
    u = np.random.Generator(np.random.Philox(key=seed)).random(probs.shape[0])
    return (u < probs).astype(np.float32)


def flip_rate(y: np.ndarray, ra: np.ndarray, rb: np.ndarray) -> float:
    """Fraction of labels that disagree with the ground-truth ordering (ties excluded)."""
    keep = ra != rb
    if not np.any(keep):
        return float("nan")
    truth = (ra > rb)[keep]
    return float(np.mean((y[keep] > 0.5) != truth))
