"""The measurement maths of PreferenceEKF: predict, the iterated (Gauss–Newton) update,
its noise models, and the warm-up evidence (paper §4 and appendix "EKF with Bradley-Terry
Likelihood"; the filter itself is :mod:`prefekf.posteriors.subspace_ekf`).

All functions are pure and unbatched over one scalar measurement p = h(z) ∈ (0, 1);
shapes: z, μ ``[d]``, Σ ``[d, d]``.
"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp
from jax import Array

from ..maths.linalg import joseph_update, symmetrize

__all__ = ["predict", "iterated_update", "moment_variance", "moment_update", "vb_noise_update", "warmup_log_evidence",
           "LINE_SEARCH_STEPS"]


def predict(mean: Array, cov: Array, process_var: float) -> tuple[Array, Array]:
    """Identity dynamics: μ⁻ = μ, Σ⁻ = Σ + U with U = process_var·I."""
    return mean, cov + process_var * jnp.eye(cov.shape[-1], dtype=cov.dtype)


def moment_variance(p: Array, floor: float, scale: float) -> Array:
    """The Bernoulli label's own variance at the linearisation point, as the scalar
    measurement variance: V(p) = max(p (1 − p), floor) · scale.

    With V = p(1 − p) and h = σ(logit) the Gauss–Newton iteration of
    :func:`iterated_update` is Newton's method on the Bradley–Terry log-likelihood plus
    the Gaussian prior: its fixed point is the MAP, and the Joseph covariance there is the
    Laplace approximation (the conditional-moments Gaussian filter of Tronarp et al. 2018;
    online natural gradient, Ollivier 2018). The floor keeps S > 0 where p saturates."""
    return jnp.maximum(p * (1.0 - p), floor) * scale


def iterated_update(
    mean_pred: Array, cov_pred: Array, h: Callable[[Array], Array], y: Array, obs_var: float, n_linearize: int
) -> tuple[Array, Array, tuple[Array, Array]]:
    """Gauss–Newton iterated EKF measurement update for a scalar measurement.

    From the predicted belief (μ⁻ ``[d]``, Σ⁻ ``[d, d]``) and linearisation point z_0 = μ⁻,
    for k = 0 … n−1:
        H_k = ∇h(z_k)                                   ``[d]``
        S_k = H_k Σ⁻ H_kᵀ + V                           scalar (V = ``obs_var`` here is the
                                                        variance of the scalar measurement)
        K_k = Σ⁻ H_kᵀ / S_k                             ``[d]``
        z_{k+1} = μ⁻ + K_k (y − h(z_k) − H_k (μ⁻ − z_k))
    Posterior: μ = z_n, Σ = (I − K H) Σ⁻ (I − K H)ᵀ + K V Kᵀ with the last (K, H).
    Only the linearisation point moves; every iteration conditions the *predicted* belief
    on the label once, so n = 1 is the standard EKF and a linear h gives the exact Kalman
    update for any n.

    Returns (mean, cov, (S_last, h(z_n))).
    """

    def relinearise(z, _):
        h_z, jac = jax.value_and_grad(h)(z)
        s = jac @ cov_pred @ jac + obs_var
        gain = cov_pred @ jac / s
        z_next = mean_pred + gain * (y - h_z - jac @ (mean_pred - z))
        return z_next, (gain, jac, s)

    z, (gains, jacs, ss) = jax.lax.scan(relinearise, mean_pred, None, length=n_linearize)
    gain, jac, s = gains[-1], jacs[-1], ss[-1]
    cov = joseph_update(cov_pred, gain[:, None], jac[None, :], jnp.full((1, 1), obs_var, cov_pred.dtype))
    return z, cov, (s, h(z))


#: Step lengths tried, in order, by :func:`moment_update`'s backtracking.
LINE_SEARCH_STEPS = (1.0, 0.5, 0.25, 0.125, 0.0625)


def _neg_log_posterior(quad: Array, p: Array, y: Array) -> Array:
    """J = ½ (z − μ⁻)ᵀ Σ⁻⁻¹ (z − μ⁻) − [y log p + (1 − y) log(1 − p)] (``quad`` is the
    quadratic form; p clipped to [1e−7, 1 − 1e−7] for the logs)."""
    p = jnp.clip(p, 1e-7, 1.0 - 1e-7)
    return 0.5 * quad - (y * jnp.log(p) + (1.0 - y) * jnp.log1p(-p))


def moment_update(
    mean_pred: Array, cov_pred: Array, h: Callable[[Array], Array], y: Array, n_linearize: int, floor: float, scale: float
) -> tuple[Array, Array, tuple[Array, Array, Array]]:
    """Iterated EKF update with the moment-matched variance V_k = :func:`moment_variance`
    (p(z_k)) at each linearisation point, and a backtracking line search on each step.

    The Gauss–Newton step of :func:`iterated_update` with V_k is a Newton step on J (see
    :func:`_neg_log_posterior`): J's stationary point is the fixed point of the iteration,
    the MAP. Undamped, Newton can cycle on a surprising label with a wide prior along ∇h
    (logit variance ≫ 1: the iterates jump between two points); so each step takes the
    first length α in :data:`LINE_SEARCH_STEPS` that does not increase J, as in the
    line-search IEKF of Skoglund, Hendeby & Axehill (2015). J is O(d²) here: every iterate
    is z = μ⁻ + Σ⁻ u (the Gauss–Newton candidate has u_c = H (y − h + H (z − μ⁻)) / S), so
    the quadratic form is uᵀ Σ⁻ u without a solve.

    Posterior: μ = z_n, Σ = Joseph form with the last (K, H, V). Returns (mean, cov,
    (S_last, h(z_n), V_last)).
    """
    steps = jnp.asarray(LINE_SEARCH_STEPS, cov_pred.dtype)

    def relinearise(carry, _):
        z, u, j_now = carry
        h_z, jac = jax.value_and_grad(h)(z)
        v = moment_variance(h_z, floor, scale).astype(cov_pred.dtype)
        cov_jac = cov_pred @ jac
        s = jac @ cov_jac + v
        r = (y - h_z - jac @ (mean_pred - z)) / s
        u_c, cov_uc = jac * r, cov_jac * r                         # Σ⁻ u_c = K (y − h − H (μ⁻ − z)): the Gauss–Newton step
        cov_u = cov_pred @ u
        uu, uc, cc = u @ cov_u, u @ cov_uc, u_c @ cov_uc

        def try_step(a):
            quad = (1 - a) ** 2 * uu + 2 * a * (1 - a) * uc + a * a * cc
            z_a = mean_pred + (1 - a) * cov_u + a * cov_uc
            return _neg_log_posterior(quad, h(z_a), y), z_a

        js, zs = jax.vmap(try_step)(steps)
        ok = js <= j_now
        pick = jnp.where(jnp.any(ok), jnp.argmax(ok), steps.shape[0] - 1)
        a = steps[pick]
        return (zs[pick], (1 - a) * u + a * u_c, js[pick]), (cov_jac / s, jac, s, v)

    zero = jnp.zeros_like(mean_pred)
    j0 = _neg_log_posterior(jnp.zeros((), cov_pred.dtype), h(mean_pred), y)
    (z, _, _), (gains, jacs, ss, vs) = jax.lax.scan(relinearise, (mean_pred, zero, j0), None, length=n_linearize)
    gain, jac, s, v = gains[-1], jacs[-1], ss[-1], vs[-1]
    cov = joseph_update(cov_pred, gain[:, None], jac[None, :], jnp.reshape(v, (1, 1)))
    return z, cov, (s, h(z), v)


def vb_noise_update(
    mean_pred: Array, cov_pred: Array, h: Callable[[Array], Array], y: Array, a_pred: Array, b_pred: Array,
    n_linearize: int, n_vb: int,
) -> tuple[Array, Array, Array, Array, tuple[Array, Array]]:
    """Iterated EKF update with the scalar measurement variance learnt by variational Bayes.

    Mean-field q(z) q(V), q(V) = IG(a, b) (Särkkä & Nummenmaa 2009, static noise):
        a = a⁻ + ½;  V̂_0 = b⁻ / a⁻;  for j = 1 … n_vb:
            (μ_j, Σ_j) = iterated_update(μ⁻, Σ⁻, h, y, V̂_{j−1})
            b_j = b⁻ + ½ [(y − h(μ_j))² + H Σ_j Hᵀ],  H = ∇h(μ_j)   (expected squared residual)
            V̂_j = b_j / a
    Returns (μ_{n_vb}, Σ_{n_vb}, a, b_{n_vb}, (S_last, V̂_{n_vb − 1})): the returned belief is
    conditioned on V̂_{n_vb − 1}. Deterministic, O(n_vb · n_linearize · d²).
    """
    a = a_pred + 0.5

    def step(carry, _):
        v = carry[0]
        mean, cov, (s, _) = iterated_update(mean_pred, cov_pred, h, y, v, n_linearize)
        h_mu, jac = jax.value_and_grad(h)(mean)
        b = b_pred + 0.5 * ((y - h_mu) ** 2 + jac @ cov @ jac)
        return (b / a, mean, cov, s, v, b), None

    v0 = b_pred / a_pred
    init = (v0, mean_pred, cov_pred, jnp.zeros((), cov_pred.dtype), v0, b_pred)
    (_, mean, cov, s, v_used, b), _ = jax.lax.scan(step, init, None, length=n_vb)
    return mean, cov, a, b, (s, v_used)


def warmup_log_evidence(resid: Array, jac: Array, prior_vars: Array, noise_var: float) -> Array:
    """Linearised (EKF) log marginal likelihood of the warm-up labels for each W.

    With h(z) ≈ h(0) + H z, z ~ N(0, W I), y = h(z) + N(0, v I) (v = ``noise_var``, the
    scalar measurement variance):
        log p(y | W) = log N(r; 0, C),  r = y − h(0) ``[n]``,  C = W H Hᵀ + v I ``[n, n]``,
    H = ``jac`` ``[n, d]``; ``prior_vars [G]`` → ``[G]``.
    """
    n = resid.shape[0]
    gram = jac @ jac.T

    def one(w):
        chol = jnp.linalg.cholesky(symmetrize(w * gram + noise_var * jnp.eye(n, dtype=gram.dtype)))
        alpha = jax.scipy.linalg.solve_triangular(chol, resid, lower=True)
        return -0.5 * alpha @ alpha - jnp.sum(jnp.log(jnp.diag(chol))) - 0.5 * n * jnp.log(2 * jnp.pi)

    return jax.vmap(one)(prior_vars)
