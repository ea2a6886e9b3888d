"""Acquisition scores over a pool of queries, picked by name from :data:`ACQUISITIONS`.

Every score takes ``(key, probs)`` with ``probs [P, M]`` = p_{θ_m}(τ_a ≻ τ_b) for each
pool query and sampled model (model axis last) and returns ``[P]``; the next query is
the arg-max among queries not yet asked (:func:`select`).
"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp
from jax import Array
from jax.scipy.special import xlogy

__all__ = ["infogain", "disagreement", "entropy", "random_scores", "ACQUISITIONS", "select", "binary_entropy"]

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


def random_scores(key: Array, probs: Array) -> Array:
    """Uniform random scores: with :func:`select` this samples without replacement."""
    return jax.random.uniform(key, probs.shape[:1])


ACQUISITIONS: dict[str, Callable[[Array, Array], Array]] = {
    "infogain": infogain,
    "disagreement": disagreement,
    "entropy": entropy,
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
