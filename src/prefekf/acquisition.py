"""Acquisition scores over a pool of queries, picked by name from :data:`ACQUISITIONS`.

Every score takes ``(key, probs)`` with ``probs [P, M]`` = p_{θ_m}(τ_a ≻ τ_b) for each
pool query and sampled model (model axis last) and returns ``[P]``. A selection rule
then picks the next query among those not yet asked (:data:`SELECTIONS`):

- ``"argmax"`` (the paper): the best score (:func:`select`).
- ``"power"``: a draw with probability ∝ score^γ (:func:`select_power`; PowerBALD, Kirsch
  et al. 2023, "Stochastic Batch Acquisition"). Arg-max acquisition keeps asking the
  pairs nearest the model's decision boundary; when the reward class cannot separate the
  labels (SOAR eggplant's success/failure from 7-d proprioception: a linear reward fit
  to *all* training pairs is right 74 % of the time), many of those pairs are ones even
  that model gets wrong (38 % of the asked pairs against 25 % of the pool; BENCHMARKS.md)
  and the posterior fits them. Sampling ∝ score keeps the preference for informative
  pairs but spreads the queries over the pool; γ → ∞ recovers arg-max.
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
