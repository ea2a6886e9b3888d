"""Synthetic annotators.

- Bradley–Terry oracle (dense rewards): ground-truth segment returns are normalised,
  then y ~ Bernoulli(σ(β (R̃_a − R̃_b))) with β = 7 (SPEC §1). The default normalisation
  standardises returns (R̃ = (R − mean) / std) with statistics of the *training-pool*
  segment returns (never the test pairs); test returns use the same affine map. Measured
  on the built-in tasks this gives 5–17 % flipped labels, the paper's "roughly 5–15 %";
  min–max scaling to [0, 1] (``norm="minmax"``) gives 19–37 % because a few extreme
  segments stretch the range. Every query's
  label is drawn once, up front, so it does not depend on which queries get asked.
- Success-vs-failure oracle (SOAR): the successful trajectory is preferred, no noise; the
  labels come with the pairs (see :func:`prefekf.queries.sample_success_failure_pairs`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .datasets.base import TrajectoryDataset
from .queries import QuerySet

__all__ = ["ORACLE_NORMS", "BTOracle", "segment_true_returns", "fit_bt_oracle", "bt_labels", "flip_rate"]


def segment_true_returns(dataset: TrajectoryDataset, qs: QuerySet) -> tuple[np.ndarray, np.ndarray]:
    """Ground-truth returns (float64) of slots a and b."""
    csum = np.concatenate([[0.0], np.cumsum(dataset.rewards, dtype=np.float64)])
    ra = csum[qs.a_start + qs.a_len] - csum[qs.a_start]
    rb = csum[qs.b_start + qs.b_len] - csum[qs.b_start]
    return ra, rb


ORACLE_NORMS = ("zscore", "minmax")


@dataclass(frozen=True)
class BTOracle:
    """BT annotator with returns mapped by R̃ = (R − center) / scale before the logit."""

    beta: float = 7.0
    center: float = 0.0
    scale: float = 1.0

    def probs(self, ra: np.ndarray, rb: np.ndarray) -> np.ndarray:
        """p(a ≻ b) = σ(β (R̃_a − R̃_b)) (the centre cancels)."""
        z = self.beta * (ra - rb) / self.scale
        return 1.0 / (1.0 + np.exp(-z))


def fit_bt_oracle(ra: np.ndarray, rb: np.ndarray, beta: float = 7.0, norm: str = "zscore") -> BTOracle:
    """Return normalisation fitted on (training) segment returns: ``zscore`` or ``minmax``."""
    if norm not in ORACLE_NORMS:
        raise ValueError(f"oracle norm must be one of {ORACLE_NORMS}, got {norm!r}")
    allr = np.concatenate([ra, rb])
    if norm == "zscore":
        center, scale = float(allr.mean()), float(allr.std())
    else:
        center, scale = float(allr.min()), float(allr.max() - allr.min())
    if not scale > 0:
        scale = 1.0  # constant reward: every label is a coin flip
    return BTOracle(beta=beta, center=center, scale=scale)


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
