"""Acquisition scores over a pool of queries, picked by name from :data:`ACQUISITIONS`.

Every score takes ``(key, probs)`` with ``probs [P, M]`` = p_{θ_m}(τ_a ≻ τ_b) for each
pool query and sampled model (model axis last) and returns ``[P]``. InfoGain, disagreement
and entropy are row-wise; EPIG (:func:`epig`) scores each row against target rows drawn
from the pool. A selection rule then picks the next query among those not yet asked
(:data:`SELECTIONS`):

- ``"argmax"`` (the paper): the best score (:func:`select`).
- ``"power"``: a draw with probability ∝ score^γ (:func:`select_power`; PowerBALD, Kirsch
  et al. 2023, "Stochastic Batch Acquisition"). Arg-max acquisition keeps asking the
  pairs nearest the model's decision boundary; when the reward class cannot separate the
  labels (SOAR's success/failure from 7-d proprioception), many of those pairs are ones
  even a model fit to all training pairs gets wrong, and the posterior fits them
  (BENCHMARKS.md, "SOAR: active querying and the test split"). Sampling ∝ score keeps the preference for informative
  pairs but spreads the queries over the pool; γ → ∞ recovers arg-max. PreferenceEKF's
  default (γ = 2): on its posterior, arg-max InfoGain picks the pairs with the most
  disagreement along subspace directions that do not carry the test pairs' errors, and
  taught it less than random pairs; the draw ∝ InfoGain² beat random pairs
  (BENCHMARKS.md, "Active querying: diagnosis"). The baselines keep arg-max.
"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp
from jax import Array
from jax.scipy.special import xlogy

__all__ = [
    "infogain",
    "disagreement",
    "entropy",
    "epig",
    "epig_quadratic",
    "EPIG_ESTIMATORS",
    "EPIG_BLOCK_ROWS",
    "random_scores",
    "ACQUISITIONS",
    "select",
    "select_power",
    "SELECTIONS",
    "make_selector",
    "binary_entropy",
]

_LN2 = 0.6931471805599453


def binary_entropy(p: Array) -> Array:
    """H(p) in bits, exact at p ∈ {0, 1}."""
    return -(xlogy(p, p) + xlogy(1.0 - p, 1.0 - p)) / _LN2


def infogain(key: Array, probs: Array) -> Array:
    """Sample estimate of I(θ; y | Q) in bits (Bıyık et al. 2020):

        (1/M) Σ_{y∈{0,1}} Σ_m P_m(y) log2( M P_m(y) / Σ_m' P_m'(y) )
      = H(P̄) − (1/M) Σ_m H(P_m),           P̄ = (1/M) Σ_m P_m.

    Computed in the entropy form (two logs per element instead of four) with xlogy, so
    saturated probabilities (0 or 1) give exact zeros, not NaNs.
    """
    del key
    return binary_entropy(jnp.mean(probs, axis=-1)) - jnp.mean(binary_entropy(probs), axis=-1)


def disagreement(key: Array, probs: Array) -> Array:
    """Variance across models of the predicted probability that a ≻ b."""
    del key
    return jnp.var(probs, axis=-1)


def entropy(key: Array, probs: Array) -> Array:
    """Entropy (bits) of the posterior predictive p(y | Q) = mean_m P_m."""
    del key
    return binary_entropy(jnp.mean(probs, axis=-1))


#: Rows per block of :func:`epig` (its [rows, K] joint is built one block at a time).
EPIG_BLOCK_ROWS = 4096
#: EPIG estimators (``--epig-estimator``): the mutual information over K drawn targets, or
#: its second-order expansion over every pool pair (:func:`epig_quadratic`).
EPIG_ESTIMATORS = ("exact", "quadratic")


def _epig_rows(probs: Array, target_probs: Array, weights: Array) -> Array:
    """EPIG in nats of each row against every target, averaged over the targets.

    With the models' weights w̃ ``[M]`` (1/M each for fresh draws):
        p₁ = P w̃ ``[N]``,  q₁ = P* w̃ ``[K]``,  p₁₁ = P diag(w̃) P*ᵀ ``[N, K]``
        p₁₀ = p₁ − p₁₁,  p₀₁ = q₁ − p₁₁,  p₀₀ = 1 − p₁ − q₁ + p₁₁   (rounding negatives clipped)
        I(y; y* | x, x*) = Σ_ab p_ab log p_ab − Σ_a p_a log p_a − Σ_b q_b log q_b
    and EPIG(x) = (1/K) Σ_k I(y; y*_k). Shapes: probs ``[N, M]``, target_probs ``[K, M]`` → ``[N]``.
    """
    # marginals clipped to [0, 1]: with saturated models Σ w̃ = 1 + ε rounds p̄ just past 1, and one
    # NaN entropy of a target would make every row's score NaN
    p1, q1 = jnp.clip(probs @ weights, 0.0, 1.0), jnp.clip(target_probs @ weights, 0.0, 1.0)
    p11 = (probs * weights) @ target_probs.T
    p10, p01 = p1[:, None] - p11, q1[None, :] - p11
    p00 = 1.0 - p1[:, None] - q1[None, :] + p11
    joint = sum(xlogy(c, c) for c in (jnp.maximum(a, 0.0) for a in (p11, p10, p01, p00)))  # [N, K]
    neg_h = lambda p: xlogy(p, p) + xlogy(1.0 - p, 1.0 - p)
    return jnp.mean(joint, axis=-1) - neg_h(p1) - jnp.mean(neg_h(q1))


def epig(key: Array, probs: Array, weights: Array | None = None, *, num_targets: int = 256,
         target_rows: int | None = None, block_rows: int = EPIG_BLOCK_ROWS) -> Array:
    """Expected predictive information gain in bits (Bickford Smith et al., AISTATS 2023):
    EPIG(x) = E_{x* ~ p*} I(y; y* | x, x*), the information a label on x gives about the
    label of a *typical* pair x*, instead of about the parameters (InfoGain/BALD).

    The targets x* are ``num_targets`` rows drawn uniformly (with replacement) from the
    first ``target_rows`` rows of ``probs`` (default all; a scoring pass that stacks pool
    and test rows passes the pool size, so targets never come from the test pairs), with
    ``fold_in(key, 2)``. ``weights [M]``: importance weights of the models (default 1/M).
    Cost O(N·K·M), built ``block_rows`` rows at a time (:func:`_epig_rows`).
    Shapes: probs ``[N, M]`` → ``[N]``.
    """
    n, m = probs.shape
    w = jnp.full((m,), 1.0 / m, probs.dtype) if weights is None else weights.astype(probs.dtype)
    idx = jax.random.randint(jax.random.fold_in(key, 2), (num_targets,), 0, n if target_rows is None else target_rows)
    targets = probs[idx]
    block = min(block_rows, n)
    pad = (-n) % block
    padded = jnp.pad(probs, ((0, pad), (0, 0)), constant_values=0.5).reshape(-1, block, m)
    nats = jax.lax.map(lambda rows: _epig_rows(rows, targets, w), padded).reshape(-1)[:n]
    return jnp.maximum(nats, 0.0) / _LN2


def epig_quadratic(key: Array, probs: Array, weights: Array | None = None, *, target_rows: int | None = None) -> Array:
    """EPIG in bits with every one of the first ``target_rows`` rows as a target (default
    all), by the second-order expansion of the mutual information of two binary labels:

        I(y; y*) ≈ C² / (2 v v*),  C = Σ_m w̃_m (p_m − p̄)(p*_m − p̄*),  v = p̄ (1 − p̄)

    (p_ab = p_a q_b + ε_ab with ε = ±C, and Σ ε² / (2 p_a q_b) = C² / (2 v v*)), exact to
    second order in the dependence, which is weak between different pairs. Averaged over
    the K targets it is one quadratic form per row,

        EPIG(x) ≈ d(x)ᵀ G d(x) / (2 v(x) K),   G = diag(w̃) D*ᵀ diag(1/v*) D* diag(w̃)  ``[M, M]``

    with d(x) = P(x) − p̄(x) ``[M]`` and D* ``[K, M]`` the targets' centred rows: O((N + K) M²),
    independent of K, so the whole pool serves as targets at the cost of a few matrix
    products and no logarithms. The key is unused (no target is drawn). Shapes: probs
    ``[N, M]`` → ``[N]``."""
    del key
    n, m = probs.shape
    w = jnp.full((m,), 1.0 / m, probs.dtype) if weights is None else weights.astype(probs.dtype)
    k = n if target_rows is None else target_rows
    pbar = probs @ w
    centred = probs - pbar[:, None]
    var = jnp.maximum(pbar * (1.0 - pbar), 1e-6)  # also where rounding puts p̄ outside [0, 1]
    targets = centred[:k] * w
    gram = targets.T @ (targets / var[:k, None])                   # [M, M]
    quad = jnp.sum((centred @ gram) * centred, axis=-1)            # [N]
    return jnp.maximum(quad, 0.0) / (2.0 * var * k) / _LN2


def random_scores(key: Array, probs: Array) -> Array:
    """Uniform random scores: with :func:`select` this samples without replacement."""
    return jax.random.uniform(key, probs.shape[:1])


ACQUISITIONS: dict[str, Callable[[Array, Array], Array]] = {
    "infogain": infogain,
    "disagreement": disagreement,
    "entropy": entropy,
    "epig": epig,
    "random": random_scores,
}


def select(scores: Array, asked: Array) -> tuple[Array, Array]:
    """Index and score of the best query not yet asked (``asked`` bool ``[P]``).

    NaN scores never win. If every query has been asked, returns index −1.
    """
    masked = jnp.where(asked | jnp.isnan(scores), -jnp.inf, scores)
    idx = jnp.argmax(masked)
    ok = ~asked[idx]
    return jnp.where(ok, idx, -1), masked[idx]


def select_power(key: Array, scores: Array, asked: Array, power: float = 1.0) -> tuple[Array, Array]:
    """Draw a query not yet asked with probability ∝ score^power (Gumbel-max on power·log s).

    Queries with a non-positive or NaN score are never drawn unless no positive score is
    left, in which case the draw is uniform over the unasked ones. Returns (index, score);
    index −1 if every query has been asked.
    """
    ok = ~asked & ~jnp.isnan(scores)
    positive = ok & (scores > 0)
    logit = jnp.where(positive, power * jnp.log(jnp.where(positive, scores, 1.0)), -jnp.inf)
    logit = jnp.where(jnp.any(positive), logit, jnp.where(ok, 0.0, -jnp.inf))
    idx = jnp.argmax(logit + jax.random.gumbel(key, scores.shape, logit.dtype))
    valid = ok[idx]
    return jnp.where(valid, idx, -1), jnp.where(valid, scores[idx], -jnp.inf)


#: Selection rules by name (see the module docstring).
SELECTIONS = ("argmax", "power")


def make_selector(rule: str = "argmax", power: float = 1.0) -> Callable[[Array, Array, Array], tuple[Array, Array]]:
    """``choose(key, scores, asked) -> (index, score)`` for a rule in :data:`SELECTIONS`."""
    if rule == "argmax":
        return lambda key, scores, asked: select(scores, asked)
    if rule == "power":
        if not power > 0:
            raise ValueError(f"selection_power must be > 0, got {power}")
        return lambda key, scores, asked: select_power(key, scores, asked, power)
    raise ValueError(f"selection must be one of {list(SELECTIONS)}, got {rule!r}")
