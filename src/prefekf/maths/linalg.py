"""Linear-algebra helpers shared by every Gaussian belief in the package.

One jitter constant, Cholesky-based PSD solves, symmetrisation and the Joseph-form
covariance update; every covariance update in the package ends symmetric.
"""

from __future__ import annotations

import jax.numpy as jnp
import jax.scipy.linalg as jsl
from jax import Array

__all__ = ["JITTER", "symmetrize", "add_jitter", "psd_solve", "psd_inverse", "joseph_update", "sample_mvn"]

#: Diagonal jitter added before a Cholesky factorisation of a covariance/precision.
JITTER = 1e-6


def symmetrize(a: Array) -> Array:
    """(A + Aᵀ) / 2 over the last two axes."""
    return 0.5 * (a + jnp.swapaxes(a, -1, -2))


def add_jitter(a: Array, jitter: float = JITTER) -> Array:
    """A + jitter·I for a square ``[..., d, d]`` matrix."""
    return a + jitter * jnp.eye(a.shape[-1], dtype=a.dtype)


def psd_solve(a: Array, b: Array, jitter: float = JITTER) -> Array:
    """Solve A x = b for symmetric positive-definite A ``[d, d]`` via Cholesky.

    ``b`` is ``[d]`` or ``[d, k]``.
    """
    chol = jnp.linalg.cholesky(add_jitter(symmetrize(a), jitter))
    return jsl.cho_solve((chol, True), b)


def psd_inverse(a: Array, jitter: float = JITTER) -> Array:
    """Inverse of a symmetric positive-definite matrix, returned symmetric."""
    return symmetrize(psd_solve(a, jnp.eye(a.shape[-1], dtype=a.dtype), jitter))


def joseph_update(cov_pred: Array, gain: Array, jac: Array, obs_cov: Array) -> Array:
    """Joseph-form covariance update.

    Σ = (I − K H) Σ⁻ (I − K H)ᵀ + K V Kᵀ

    Shapes: Σ⁻ ``[d, d]``, K ``[d, k]``, H ``[k, d]``, V ``[k, k]``. Equal to the standard
    form (I − K H) Σ⁻ in exact arithmetic when K is the optimal gain, but stays
    symmetric positive semi-definite under rounding and for any gain.
    """
    d = cov_pred.shape[-1]
    i_kh = jnp.eye(d, dtype=cov_pred.dtype) - gain @ jac
    return symmetrize(i_kh @ cov_pred @ i_kh.T + gain @ obs_cov @ gain.T)


def sample_mvn(key: Array, mean: Array, cov: Array, n: int, jitter: float = JITTER) -> Array:
    """``n`` draws from N(mean, cov): ``[n, d]`` (Cholesky of the jittered covariance)."""
    import jax

    chol = jnp.linalg.cholesky(add_jitter(symmetrize(cov), jitter))
    eps = jax.random.normal(key, (n, mean.shape[-1]), dtype=mean.dtype)
    return mean + eps @ chol.T
