"""Statistics for comparing sets of runs (paper appendix "Statistical testing"): bootstrap confidence intervals,
normalised AUC of a learning curve, one-sided bootstrap tests and Cohen's d.

Pure NumPy. Every resampling function takes a ``seed`` and builds its own
``np.random.Generator``, so results are reproducible and no global state is touched.

Resampling is done through multinomial *counts*: one bootstrap resample of ``n`` runs is
a count vector ``c`` (``Σ c = n``) and its mean is ``c @ x / n``. This is the same
distribution as drawing indices with replacement, but needs ``[n_resamples, n]`` memory
instead of ``[n_resamples, n, steps]`` for a per-step curve.
"""

from __future__ import annotations

import math
import warnings
from typing import NamedTuple

import numpy as np

__all__ = [
    "BootstrapCI",
    "TestResult",
    "bootstrap_ci",
    "normalized_auc",
    "one_sided_bootstrap_test",
    "cohens_d",
    "effect_size_label",
]


class BootstrapCI(NamedTuple):
    """Mean with percentile-bootstrap confidence interval and standard error.

    Scalars for a 1-D sample; arrays of shape ``[steps]`` for a ``[runs, steps]`` sample.
    """

    mean: np.ndarray   # sample mean (NaN-aware)
    low: np.ndarray    # lower percentile-bootstrap bound
    high: np.ndarray   # upper percentile-bootstrap bound
    se: np.ndarray     # standard error sd / √n (sd with ddof = 1; NaN for n < 2)
    n: np.ndarray      # number of non-NaN values used


class TestResult(NamedTuple):
    """One-sided test of H1: mean(a) > mean(b)."""

    mean_a: float
    mean_b: float
    mean_diff: float   # mean(a) − mean(b)
    p_value: float     # bootstrap p-value under H0: equal means
    cohens_d: float    # (mean(a) − mean(b)) / pooled sd
    effect_size: str   # negligible | small | medium | large (by |d|)
    lower: float       # one-sided 95 % lower bound of the difference: interval (lower, ∞)
    n_a: int
    n_b: int
    n_resamples: int


def _resample_counts(rng: np.random.Generator, n: int, n_resamples: int) -> np.ndarray:
    """``[n_resamples, n]`` multinomial counts: how often each of ``n`` items is drawn."""
    return rng.multinomial(n, np.full(n, 1.0 / n), size=n_resamples).astype(np.float64)


def _boot_means(rng: np.random.Generator, x: np.ndarray, n_resamples: int) -> np.ndarray:
    """Bootstrap means of ``x [n, k]`` (NaN = missing) → ``[n_resamples, k]``."""
    counts = _resample_counts(rng, x.shape[0], n_resamples)
    valid = ~np.isnan(x)
    with np.errstate(invalid="ignore", divide="ignore"):
        return (counts @ np.where(valid, x, 0.0)) / (counts @ valid.astype(np.float64))


def bootstrap_ci(
    x: np.ndarray, *, n_resamples: int = 10000, confidence: float = 0.95, seed: int = 0
) -> BootstrapCI:
    """Mean, percentile-bootstrap CI and standard error of ``x``.

    Args:
        x: ``[n]`` values, or ``[runs, steps]`` — then every column (step) gets its own mean
            and CI, resampling whole runs (rows) so the columns stay paired. NaN marks a
            missing value (e.g. a run with fewer steps) and is left out of that column.
        n_resamples: bootstrap resamples.
        confidence: two-sided coverage; the bounds are the ``(1 ∓ confidence)/2`` quantiles
            of the bootstrap distribution of the mean (the percentile method, as
            ``scipy.stats.bootstrap(..., method="percentile")``).
        seed: seed of the resampling generator.

    A column with one value has a zero-width interval and NaN standard error; a column
    with none is all NaN.
    """
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence={confidence!r}: must be in (0, 1)")
    if n_resamples < 1:
        raise ValueError(f"n_resamples={n_resamples!r}: must be >= 1")
    arr = np.asarray(x, np.float64)
    if arr.ndim not in (1, 2) or arr.shape[0] == 0:
        raise ValueError(f"x has shape {arr.shape}: expected [n] or [runs, steps] with n >= 1")
    scalar = arr.ndim == 1
    a2 = arr[:, None] if scalar else arr
    n = np.sum(~np.isnan(a2), axis=0)
    with np.errstate(invalid="ignore", divide="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN columns: NaN, not a warning
        mean = np.nanmean(a2, axis=0)
        sd = np.nanstd(a2, axis=0, ddof=1) if a2.shape[0] >= 2 else np.full(a2.shape[1], np.nan)
        se = np.where(n >= 2, sd, np.nan) / np.sqrt(n)
        boots = _boot_means(np.random.default_rng(seed), a2, n_resamples)
        alpha = (1.0 - confidence) / 2.0
        low = np.nanquantile(boots, alpha, axis=0)
        high = np.nanquantile(boots, 1.0 - alpha, axis=0)
    out = BootstrapCI(mean, low, high, se, n)
    if scalar:
        return BootstrapCI(*(np.asarray(v[0]) for v in out))
    return out


def normalized_auc(curve: np.ndarray) -> np.ndarray:
    """Normalised area under a learning curve: its mean height.

    Definition: the trapezoid-rule area under the piecewise-linear curve through the
    points ``(t, y_t)``, ``t = 0 … T−1`` (one point per step: after warm-up and after each
    label), divided by the length ``T − 1`` of the step axis. Equivalently the area with
    the step axis rescaled to [0, 1]; it is in the units of ``y`` (for the test
    log-likelihood: nats), and a flat curve at height ``c`` has AUC ``c``. A curve with a
    single point has AUC equal to that point.

        AUC = (1 / (T − 1)) · Σ_{t=0}^{T−2} (y_t + y_{t+1}) / 2

    Example: ``[0, 1, 2]`` → area 2 over length 2 → 1.0.

    Args:
        curve: ``[T]`` one curve, or ``[runs, T]`` one curve per run.

    Returns:
        a scalar for ``[T]``, ``[runs]`` for ``[runs, T]``.
    """
    y = np.asarray(curve, np.float64)
    if y.ndim not in (1, 2) or y.shape[-1] == 0:
        raise ValueError(f"curve has shape {y.shape}: expected [T] or [runs, T] with T >= 1")
    if y.shape[-1] == 1:
        return y[..., 0]
    area = np.sum((y[..., 1:] + y[..., :-1]) / 2.0, axis=-1)
    return area / (y.shape[-1] - 1)


def cohens_d(a: np.ndarray, b: np.ndarray) -> float:
    """Cohen's d with the pooled standard deviation:

        d = (ā − b̄) / s_p,   s_p² = ((n_a − 1) s_a² + (n_b − 1) s_b²) / (n_a + n_b − 2)

    (s² with ddof = 1). If ``s_p = 0``: 0 when the means are equal, else ±inf.
    """
    a = _clean(a, "a")
    b = _clean(b, "b")
    if a.size + b.size < 3:
        raise ValueError("cohens_d needs at least 3 values in total")
    diff = float(a.mean() - b.mean())
    ss = (np.sum((a - a.mean()) ** 2) + np.sum((b - b.mean()) ** 2)) / (a.size + b.size - 2)
    sp = math.sqrt(float(ss))
    if sp == 0.0:
        return 0.0 if diff == 0.0 else math.copysign(math.inf, diff)
    return diff / sp


def effect_size_label(d: float) -> str:
    """Cohen's conventional label by ``|d|``: negligible < 0.2 ≤ small < 0.5 ≤ medium < 0.8 ≤ large."""
    ad = abs(d)
    if ad < 0.2:
        return "negligible"
    if ad < 0.5:
        return "small"
    if ad < 0.8:
        return "medium"
    return "large"


def one_sided_bootstrap_test(
    a: np.ndarray, b: np.ndarray, *, n_resamples: int = 10000, confidence: float = 0.95, seed: int = 0
) -> TestResult:
    """One-sided bootstrap test of H1: mean(a) > mean(b), for two unpaired groups.

    - Observed statistic: Δ = ā − b̄.
    - p-value (shift method, Efron & Tibshirani 1993 §16.4): under H0 both groups are
      shifted to the pooled mean, ``a' = a − ā + m``, ``b' = b − b̄ + m``; each is resampled
      with replacement independently, and p is the fraction of resampled differences
      ``ā'* − b̄'* ≥ Δ``. Two identical groups give p ≈ 0.5; well-separated groups p ≈ 0
      (a p of 0 means "< 1 / n_resamples").
    - One-sided ``confidence`` interval ``(lower, ∞)`` for the true difference: ``lower`` is
      the ``1 − confidence`` quantile of the unshifted bootstrap differences
      ``ā* − b̄*`` (percentile method).
    - Effect size: :func:`cohens_d` and :func:`effect_size_label`.

    NaNs are dropped. Both groups need at least one value, and three in total.
    """
    a = _clean(a, "a")
    b = _clean(b, "b")
    if n_resamples < 1:
        raise ValueError(f"n_resamples={n_resamples!r}: must be >= 1")
    rng = np.random.default_rng(seed)
    diff = float(a.mean() - b.mean())
    ca = _resample_counts(rng, a.size, n_resamples)
    cb = _resample_counts(rng, b.size, n_resamples)
    # Bootstrap means of both groups from the same counts: unshifted for the interval,
    # shifted to the pooled mean for the null distribution (a shift moves every mean equally).
    boot = ca @ a / a.size - cb @ b / b.size
    null = boot - diff  # = mean(a'*) − mean(b'*), since a' = a − ā + m and b' = b − b̄ + m
    # A tolerance for the comparison keeps exact ties (identical groups) from depending on
    # floating-point rounding of the shift.
    tol = 1e-12 * max(1.0, abs(diff), float(np.max(np.abs(np.concatenate([a, b])))))
    p = float(np.mean(null >= diff - tol))
    lower = float(np.quantile(boot, 1.0 - confidence))
    d = cohens_d(a, b)
    return TestResult(float(a.mean()), float(b.mean()), diff, p, d, effect_size_label(d), lower, int(a.size), int(b.size), n_resamples)


def _clean(x: np.ndarray, name: str) -> np.ndarray:
    arr = np.asarray(x, np.float64).ravel()
    arr = arr[~np.isnan(arr)]
    if arr.size == 0:
        raise ValueError(f"group {name!r} has no (non-NaN) values")
    return arr
