"""Amortised pool scoring: reuse posterior draws across labels by importance reweighting.

Scoring the pool with M fresh posterior draws costs one full pass per label (M reward
networks over every touched state). A Gaussian belief N(μ_t, Σ_t) over the subspace
coordinates z ∈ R^d (PreferenceEKF) changes little per label, so the draws z_m of an
earlier belief N(μ_s, Σ_s) and their per-model pool/test probabilities P[:, m] can be
kept and reweighted to the current belief (self-normalised importance sampling):

    log w_m = log N(z_m; μ_t, Σ_t) − log q(z_m),      w̃ = softmax(log w)      [M]
    ESS     = 1 / Σ_m w̃_m²                            (M for equal weights)

with q the density the draws came from (:func:`draw` stores it). Redraw and rescore
only when ESS < threshold · M (:func:`needs_redraw`). The weighted estimators replace
the 1/M averages of :mod:`prefekf.maths.scoring.acquisition`:

    P̄      = Σ_m w̃_m P_m                              predictive mean  [Q]
    I       = H(P̄) − Σ_m w̃_m H(P_m)                  InfoGain (bits)   [Q]
    Var     = Σ_m w̃_m (P_m − P̄)²                     disagreement      [Q]
    H       = H(P̄)                                    entropy (bits)    [Q]

Rolling refresh (a variant): redraw only a group of the M draws from each new belief;
the draws then come from a mixture of the last few beliefs and the balance-heuristic
weight p_t(z) / Σ_j (n_j / M) q_j(z) (Veach & Guibas 1995; multiple importance sampling)
replaces p_t / q (:func:`mixture_log_density`, :func:`rolling_step`): every label costs
1/R of a pass and the draws never lag more than R − 1 labels (how many full passes plain
reweighting needs and what ESS the rolling refresh keeps: BENCHMARKS.md, "Amortised
scoring and bfloat16").

Everything here is a pure function (no jit); the loop jits. Densities use the same
jittered covariance Σ + JITTER·I that :func:`prefekf.maths.linalg.sample_mvn` samples from, so
the proposal density is that of the draws actually made.
"""

from __future__ import annotations

import math
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl
from jax import Array

from .acquisition import binary_entropy, epig
from ..linalg import JITTER, add_jitter, symmetrize

__all__ = [
    "Draws",
    "gaussian_logpdf",
    "mixture_log_density",
    "draw",
    "log_importance_weights",
    "importance_weights",
    "effective_sample_size",
    "needs_redraw",
    "weighted_mean",
    "weighted_infogain",
    "weighted_infogain_from_entropies",
    "weighted_disagreement",
    "weighted_entropy",
    "WEIGHTED_ACQUISITIONS",
    "ScoringCache",
    "init_cache",
    "reweight_or_redraw",
    "RollingCache",
    "init_rolling",
    "rolling_step",
]

_LOG_2PI = math.log(2.0 * math.pi)


class Draws(NamedTuple):
    """Posterior draws kept between labels.

    Fields:
        z:     ``[M, d]`` subspace coordinates of the draws.
        log_q: ``[M]`` log density of each draw under the distribution it was drawn from.
    """

    z: Array
    log_q: Array


def _cholesky(cov: Array, jitter: float) -> Array:
    """Lower Cholesky factor L of Σ + jitter·I (symmetrised): ``[d, d]``."""
    return jnp.linalg.cholesky(add_jitter(symmetrize(cov), jitter))


def _logpdf_chol(z: Array, mean: Array, chol: Array) -> Array:
    """log N(z; μ, L Lᵀ) = −½ ‖L⁻¹(z − μ)‖² − Σ_i log L_ii − (d/2) log 2π.

    Shapes: z ``[M, d]``, μ ``[d]``, L ``[d, d]`` → ``[M]``."""
    u = jsl.solve_triangular(chol, (z - mean).T, lower=True)  # [d, M]
    half_logdet = jnp.sum(jnp.log(jnp.diagonal(chol)))
    return -0.5 * jnp.sum(u * u, axis=0) - half_logdet - 0.5 * z.shape[-1] * _LOG_2PI


def gaussian_logpdf(z: Array, mean: Array, cov: Array, jitter: float = JITTER) -> Array:
    """log N(z_m; μ, Σ + jitter·I) for each row: ``z [M, d], μ [d], Σ [d, d] → [M]``."""
    return _logpdf_chol(z, mean, _cholesky(cov, jitter))


def mixture_log_density(z: Array, means: Array, covs: Array, counts: Array, jitter: float = JITTER) -> Array:
    """log q_mix(z) = log Σ_j (n_j / Σn) N(z; μ_j, Σ_j + jitter·I), the balance-heuristic
    proposal of draws made in groups (n_j from belief j).

    Shapes: z ``[M, d]``, means ``[J, d]``, covs ``[J, d, d]``, counts ``[J]`` → ``[M]``.
    Groups with count 0 drop out."""
    logp = jax.vmap(lambda m, c: gaussian_logpdf(z, m, c, jitter))(means, covs)  # [J, M]
    frac = counts / jnp.sum(counts)
    log_frac = jnp.where(frac > 0, jnp.log(jnp.where(frac > 0, frac, 1.0)), -jnp.inf)
    return jax.nn.logsumexp(logp + log_frac[:, None], axis=0)


def draw(key: Array, mean: Array, cov: Array, m: int, jitter: float = JITTER) -> Draws:
    """``m`` draws z ~ N(μ, Σ + jitter·I) with their log densities.

    Same draws as :func:`prefekf.maths.linalg.sample_mvn` for the same key (shared Cholesky and
    noise), so swapping it in leaves exact scoring unchanged."""
    chol = _cholesky(cov, jitter)
    eps = jax.random.normal(key, (m, mean.shape[-1]), dtype=mean.dtype)
    z = mean + eps @ chol.T
    # −½‖ε‖² is the quadratic form of z exactly (z − μ = L ε); no triangular solve needed.
    log_q = -0.5 * jnp.sum(eps * eps, axis=-1) - jnp.sum(jnp.log(jnp.diagonal(chol))) - 0.5 * mean.shape[-1] * _LOG_2PI
    return Draws(z=z, log_q=log_q)


def log_importance_weights(draws: Draws, mean: Array, cov: Array, jitter: float = JITTER) -> Array:
    """Self-normalised log weights log w̃_m, w_m ∝ N(z_m; μ_t, Σ_t) / q(z_m): ``[M]``.

    Exactly −log M for every draw when the target is the proposal."""
    log_w = gaussian_logpdf(draws.z, mean, cov, jitter) - draws.log_q
    return log_w - jax.nn.logsumexp(log_w)


def importance_weights(draws: Draws, mean: Array, cov: Array, jitter: float = JITTER) -> Array:
    """Normalised weights w̃ ``[M]`` (sum 1) of the draws for the target N(μ, Σ)."""
    return jnp.exp(log_importance_weights(draws, mean, cov, jitter))


def effective_sample_size(weights: Array) -> Array:
    """ESS = (Σ w)² / Σ w² for weights ``[M]`` (= 1 / Σ w̃² when normalised); in [1, M]."""
    return jnp.sum(weights) ** 2 / jnp.sum(weights * weights)


def needs_redraw(weights: Array, threshold: float) -> Array:
    """bool: ESS < threshold · M, the rule for redrawing and rescoring (threshold in (0, 1];
    0.5 is the usual choice in sequential Monte Carlo)."""
    return effective_sample_size(weights) < threshold * weights.shape[-1]


def weighted_mean(probs: Array, weights: Array) -> Array:
    """Weighted predictive P̄ = Σ_m w̃_m P_m: ``probs [Q, M], w̃ [M] → [Q]``."""
    return probs @ weights


def weighted_infogain(probs: Array, weights: Array) -> Array:
    """I = H(P̄) − Σ_m w̃_m H(P_m) in bits (``[Q, M], [M] → [Q]``); equals
    :func:`prefekf.maths.scoring.acquisition.infogain` for w̃ = 1/M. Non-negative up to rounding
    (binary entropy is concave)."""
    return binary_entropy(weighted_mean(probs, weights)) - binary_entropy(probs) @ weights


def weighted_infogain_from_entropies(probs: Array, entropies: Array, weights: Array) -> Array:
    """:func:`weighted_infogain` with the per-model entropies H(P_m) ``[Q, M]`` cached
    next to the probabilities: between redraws only w̃ changes, so the label's InfoGain
    is two matrix-vector products and Q logs, H(P w̃) − H(P) w̃, instead of Q·M logs."""
    return binary_entropy(weighted_mean(probs, weights)) - entropies @ weights


def weighted_disagreement(probs: Array, weights: Array) -> Array:
    """Weighted variance Σ_m w̃_m (P_m − P̄)² (``[Q, M], [M] → [Q]``); for w̃ = 1/M the
    population variance :func:`prefekf.maths.scoring.acquisition.disagreement`."""
    dev = probs - weighted_mean(probs, weights)[:, None]
    return (dev * dev) @ weights


def weighted_entropy(probs: Array, weights: Array) -> Array:
    """H(P̄) in bits of the weighted predictive (``[Q, M], [M] → [Q]``)."""
    return binary_entropy(weighted_mean(probs, weights))


def _weighted_random(key: Array, probs: Array, weights: Array) -> Array:
    del weights
    return jax.random.uniform(key, probs.shape[:1])


#: Weighted scores by acquisition name: ``score(key, probs [Q, M], w̃ [M]) -> [Q]``
#: (names as in :data:`prefekf.maths.scoring.acquisition.ACQUISITIONS`).
WEIGHTED_ACQUISITIONS: dict[str, Callable[[Array, Array, Array], Array]] = {
    "infogain": lambda key, p, w: weighted_infogain(p, w),
    "disagreement": lambda key, p, w: weighted_disagreement(p, w),
    "entropy": lambda key, p, w: weighted_entropy(p, w),
    "epig": lambda key, p, w: epig(key, p, w),
    "random": _weighted_random,
}


class ScoringCache(NamedTuple):
    """What amortised scoring keeps between labels.

    Fields:
        draws: :class:`Draws` ``z [M, d], log_q [M]``.
        probs: ``[Q, M]`` per-model pair probabilities of the draws (pool and test).
        age:   int32 scalar, labels since the draws were made.
    """

    draws: Draws
    probs: Array
    age: Array


def init_cache(key: Array, mean: Array, cov: Array, m: int, probs_of_z: Callable[[Array], Array]) -> ScoringCache:
    """Fresh draws from N(μ, Σ) and their probabilities ``probs_of_z(z [M, d]) -> [Q, M]``."""
    draws = draw(key, mean, cov, m)
    return ScoringCache(draws, probs_of_z(draws.z), jnp.zeros((), jnp.int32))


def reweight_or_redraw(
    key: Array, cache: ScoringCache, mean: Array, cov: Array, probs_of_z: Callable[[Array], Array], threshold: float
) -> tuple[ScoringCache, Array, Array]:
    """Reweight the cached draws to N(μ, Σ); if ESS < threshold · M, redraw and rescore.

    Returns ``(cache, w̃ [M], redrawn bool)``; after a redraw w̃ = 1/M. One ``lax.cond``,
    so a jitted caller runs the full pass only on the labels that redraw."""
    m = cache.draws.z.shape[0]
    w = importance_weights(cache.draws, mean, cov)
    redraw = needs_redraw(w, threshold)

    def fresh(_):
        return init_cache(key, mean, cov, m, probs_of_z), jnp.full((m,), 1.0 / m, w.dtype)

    def keep(_):
        return cache._replace(age=cache.age + 1), w

    new_cache, weights = jax.lax.cond(redraw, fresh, keep, None)
    return new_cache, weights, redraw


class RollingCache(NamedTuple):
    """Rolling refresh: M draws in R groups of M/R, group j drawn from belief ``means[j]``.

    Fields:
        z:     ``[M, d]`` draws, group j in rows j·M/R … (j+1)·M/R − 1.
        probs: ``[Q, M]`` their per-model probabilities.
        means: ``[R, d]``, covs ``[R, d, d]``: the belief each group was drawn from.
        step:  int32 scalar, refreshes done (the next one replaces group step mod R).
        entropies: ``[Q, M]`` binary entropies H(P_m) of ``probs``, kept for weighted
            InfoGain (:func:`weighted_infogain_from_entropies`: each label then computes
            the logs of the refreshed group only), or None.
        offset: ``[P]`` the subspace offset θ* the draws were scored with, kept when the
            method can change its subspace (then a new offset means a full redraw), or None.
    """

    z: Array
    probs: Array
    means: Array
    covs: Array
    step: Array
    entropies: Array | None = None
    offset: Array | None = None


def init_rolling(key: Array, mean: Array, cov: Array, m: int, groups: int, probs_of_z: Callable[[Array], Array],
                 with_entropies: bool = False) -> RollingCache:
    """All R groups drawn from N(μ, Σ) (one full pass); ``m`` divisible by ``groups``;
    ``with_entropies`` keeps H(P_m) next to the probabilities."""
    if groups < 1 or m % groups:
        raise ValueError(f"groups={groups} must be >= 1 and divide num_samples={m}")
    d = draw(key, mean, cov, m)
    tile = lambda a: jnp.broadcast_to(a, (groups, *a.shape))
    probs = probs_of_z(d.z)
    return RollingCache(d.z, probs, tile(mean), tile(cov), jnp.zeros((), jnp.int32),
                        binary_entropy(probs) if with_entropies else None)


def rolling_step(
    key: Array, cache: RollingCache, mean: Array, cov: Array, probs_of_z: Callable[[Array], Array]
) -> tuple[RollingCache, Array]:
    """Redraw and rescore one group (M/R models, 1/R of a pass) from N(μ, Σ); weight all M
    draws to N(μ, Σ) by the balance heuristic, w_m ∝ N(z_m; μ, Σ) / Σ_j (1/R) N(z_m; μ_j, Σ_j).

    ``probs_of_z(z [M/R, d]) -> [Q, M/R]``. Returns ``(cache, w̃ [M])``."""
    m, r = cache.z.shape[0], cache.means.shape[0]
    g = m // r
    j = cache.step % r
    fresh = draw(key, mean, cov, g)
    z = jax.lax.dynamic_update_slice_in_dim(cache.z, fresh.z, j * g, 0)
    group_probs = probs_of_z(fresh.z).astype(cache.probs.dtype)  # [Q, M/R]
    probs = jax.lax.dynamic_update_slice_in_dim(cache.probs, group_probs, j * g, 1)
    entropies = None
    if cache.entropies is not None:
        entropies = jax.lax.dynamic_update_slice_in_dim(cache.entropies, binary_entropy(group_probs), j * g, 1)
    means = jax.lax.dynamic_update_index_in_dim(cache.means, mean, j, 0)
    covs = jax.lax.dynamic_update_index_in_dim(cache.covs, cov, j, 0)
    log_w = gaussian_logpdf(z, mean, cov) - mixture_log_density(z, means, covs, jnp.full((r,), float(g)))
    return RollingCache(z, probs, means, covs, cache.step + 1, entropies, cache.offset), jax.nn.softmax(log_w)
