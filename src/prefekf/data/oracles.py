"""Synthetic annotators: the one place where labels come from.

- Bradley–Terry oracle (dense rewards): ground-truth segment returns are normalised,
  then y ~ Bernoulli(σ(β (R̃_a − R̃_b))) with β = 7 (paper §5.1). The default normalisation
  standardises returns (R̃ = (R − mean) / std) with statistics of the *training-pool*
  segment returns (never the test pairs); test returns use the same affine map. Measured
  on the built-in tasks this gives 5–17 % flipped labels, the paper's "roughly 5–15 %";
  min–max scaling to [0, 1] (``norm="minmax"``) gives 19–37 % because a few extreme
  segments stretch the range. Every query's
  label is drawn once, up front, so it does not depend on which queries get asked.
- Success-vs-failure oracle (SOAR, paper §5.6): the successful trajectory is preferred,
  no noise (the pairs' slots are randomised by
  :func:`prefekf.data.pairs.sample_success_failure_pairs`).

:func:`make_annotator` picks one for a dataset; both have ``labels(queries, stream)`` and
``flip_rate(queries, labels)``. ``stream`` numbers independent label streams (1: pool and
warm-up, 2: test), so a query's label never depends on which other queries exist.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from .datasets.base import TrajectoryDataset
from .pairs import QuerySet

__all__ = ["ORACLE_NORMS", "ORACLE_TIES", "TEST_STREAM", "BTOracle", "segment_true_returns", "fit_bt_oracle", "bt_labels", "flip_rate", "BTAnnotator",
           "SuccessAnnotator", "make_annotator"]


def segment_true_returns(dataset: TrajectoryDataset, qs: QuerySet) -> tuple[np.ndarray, np.ndarray]:
    """Ground-truth returns (float64) of slots a and b."""
    csum = np.concatenate([[0.0], np.cumsum(dataset.rewards, dtype=np.float64)])
    ra = csum[qs.a_start + qs.a_len] - csum[qs.a_start]
    rb = csum[qs.b_start + qs.b_len] - csum[qs.b_start]
    return ra, rb


ORACLE_NORMS = ("zscore", "minmax")
#: How the BT annotator answers a tie (equal true returns): ``coin`` — the BT model's own
#: answer, y ~ Bernoulli(½); ``equal`` — y = ½, the "equal" answer a person can give in
#: ``prefekf annotate`` (stored as y = ½ there too). On sparse rewards most segments return
#: 0 (23–58 % of the Maze2D pairs are ties), and a coin flip there is a label no reward model
#: can predict, while y = ½ says what the person saw.
ORACLE_TIES = ("coin", "equal")
#: The label stream of the test pairs (1: pool and warm-up).
TEST_STREAM = 2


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


class BTAnnotator(NamedTuple):
    """Bradley–Terry labels from a dataset's ground-truth rewards (see the module docstring)."""

    dataset: TrajectoryDataset
    oracle: BTOracle
    seed: int
    ties: str = "coin"

    def labels(self, qs: QuerySet, stream: int) -> np.ndarray:
        """Labels of ``qs`` (float32 ``[n]``): 0 / 1 drawn as in :func:`bt_labels`, and with
        ``ties="equal"`` ½ where the two true returns are equal — for the learner's labels
        only: the test stream (:data:`TEST_STREAM`) keeps the coin flips, so the test
        metrics (log-likelihood, accuracy) mean the same under either setting, and the
        other labels are the same draws either way."""
        ra, rb = segment_true_returns(self.dataset, qs)
        y = bt_labels(self.seed * 2 + stream, self.oracle.probs(ra, rb))
        if self.ties == "equal" and stream != TEST_STREAM:
            y = np.where(ra == rb, np.float32(0.5), y)
        return y

    def flip_rate(self, qs: QuerySet, y: np.ndarray) -> float:
        return flip_rate(y, *segment_true_returns(self.dataset, qs))


class SuccessAnnotator(NamedTuple):
    """Success ≻ failure labels: 1.0 where slot a holds the successful trajectory."""

    success: np.ndarray  # bool [N] per trajectory

    def labels(self, qs: QuerySet, stream: int) -> np.ndarray:
        del stream  # noise-free
        return self.success[qs.a_traj].astype(np.float32)

    def flip_rate(self, qs: QuerySet, y: np.ndarray) -> float:
        del qs, y
        return 0.0


def make_annotator(dataset: TrajectoryDataset, train_pairs: QuerySet, *, beta: float = 7.0, norm: str = "zscore",
                   seed: int = 0, ties: str = "coin") -> BTAnnotator | SuccessAnnotator:
    """The synthetic annotator of ``dataset``: success/failure when it has success flags,
    else BT on its rewards with the return normalisation fitted on ``train_pairs`` only,
    answering ties as ``ties`` says (:data:`ORACLE_TIES`)."""
    if ties not in ORACLE_TIES:
        raise ValueError(f"oracle ties must be one of {ORACLE_TIES}, got {ties!r}")
    if dataset.success is not None:
        return SuccessAnnotator(dataset.success)
    oracle = fit_bt_oracle(*segment_true_returns(dataset, train_pairs), beta=beta, norm=norm)
    return BTAnnotator(dataset, oracle, seed, ties)
