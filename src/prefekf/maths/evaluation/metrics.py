"""Evaluation metrics on predictive probabilities p̂ = p(τ_a ≻ τ_b) and labels y ∈ {0, 1}.

Probabilities are clipped to [1e-6, 1 − 1e-6] for the log-likelihood only; accuracy,
ECE, Brier and the reliability diagram use the unclipped values. Calibration is over the
probability of class "a ≻ b" on the full [0, 1] line (slots are randomised, so both
halves are populated), with equal-width bins; the last bin includes 1.0.
"""

from __future__ import annotations

import numpy as np

__all__ = ["PROB_CLIP", "log_likelihood", "accuracy", "brier", "reliability", "ece", "evaluate"]

PROB_CLIP = 1e-6


def _check(p: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    p = np.asarray(p, np.float64)
    y = np.asarray(y, np.float64)
    if p.shape != y.shape or p.ndim != 1 or p.size == 0:
        raise ValueError(f"probabilities {p.shape} and labels {y.shape} must be equal-length non-empty 1-D arrays")
    return p, y


def log_likelihood(p: np.ndarray, y: np.ndarray) -> float:
    """Mean natural-log BT likelihood of the labels."""
    p, y = _check(p, y)
    pc = np.clip(p, PROB_CLIP, 1.0 - PROB_CLIP)
    return float(np.mean(y * np.log(pc) + (1.0 - y) * np.log(1.0 - pc)))


def accuracy(p: np.ndarray, y: np.ndarray) -> float:
    """Fraction where the predicted side (a if p̂ > 0.5, b if p̂ < 0.5) matches; p̂ = 0.5 counts half."""
    p, y = _check(p, y)
    hit = np.where(p == 0.5, 0.5, ((p > 0.5) == (y > 0.5)).astype(np.float64))
    return float(np.mean(hit))


def brier(p: np.ndarray, y: np.ndarray) -> float:
    p, y = _check(p, y)
    return float(np.mean((p - y) ** 2))


def reliability(p: np.ndarray, y: np.ndarray, num_bins: int = 10) -> dict[str, list]:
    """Per equal-width bin: count, mean predicted probability, observed frequency."""
    p, y = _check(p, y)
    edges = np.linspace(0.0, 1.0, num_bins + 1)
    b = np.clip(np.digitize(p, edges[1:-1], right=False), 0, num_bins - 1)
    counts = np.bincount(b, minlength=num_bins)
    sum_p = np.bincount(b, weights=p, minlength=num_bins)
    sum_y = np.bincount(b, weights=y, minlength=num_bins)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean_p = np.where(counts > 0, sum_p / counts, np.nan)
        freq = np.where(counts > 0, sum_y / counts, np.nan)
    return {"edges": edges.tolist(), "count": counts.tolist(), "mean_pred": mean_p.tolist(), "freq": freq.tolist()}


def ece(p: np.ndarray, y: np.ndarray, num_bins: int = 10) -> float:
    """Expected calibration error: Σ_b (n_b / N) |ȳ_b − p̄_b|."""
    r = reliability(p, y, num_bins)
    n = np.asarray(r["count"], np.float64)
    gap = np.abs(np.nan_to_num(np.asarray(r["freq"])) - np.nan_to_num(np.asarray(r["mean_pred"])))
    return float(np.sum(n * gap) / np.sum(n))


def evaluate(p: np.ndarray, y: np.ndarray, num_bins: int = 10) -> dict[str, float]:
    """The per-step metrics of the paper (§5.1): log-likelihood, accuracy, ECE, Brier."""
    return {
        "test_loglik": log_likelihood(p, y),
        "test_acc": accuracy(p, y),
        "ece": ece(p, y, num_bins),
        "brier": brier(p, y),
    }
