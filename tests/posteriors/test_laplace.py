"""Laplace against closed forms (linear-Gaussian, logistic regression, dense GGN)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from testkit import BETA, CAPACITY, MODEL, SHARED_OVERRIDES, WARM_N, built, random_pairs, row
from prefekf.maths.reward_model import pair_logits, pair_probs
from prefekf.posteriors import make_method
from prefekf.posteriors.retraining import make_buffer
from prefekf.posteriors.laplace import (bt_curvature, ggn_precision, laplace_samples, lowrank_factor, lowrank_precision,
                                        lowrank_samples, precision_cholesky)



def test_laplace_linear_gaussian_equals_exact_posterior():
    """Linear 2-output model f_i(θ) = X_i θ with Gaussian noise: Laplace is exact."""
    n, k, p, sigma, lam = 30, 2, 4, 0.5, 3.0
    kx, ky, ks = jax.random.split(jax.random.key(0), 3)
    x = jax.random.normal(kx, (n, k, p))
    y = jax.random.normal(ky, (n, k))

    def outputs(theta):
        return jnp.einsum("nkp,p->nk", x, theta)

    def row_nll(f_i, y_i):
        return 0.5 * jnp.sum((y_i - f_i) ** 2) / sigma**2

    def neg_log_joint(theta):
        return jnp.sum(jax.vmap(row_nll)(outputs(theta), y)) + 0.5 * lam * jnp.sum(theta**2)

    @jax.jit
    def laplace():
        theta0 = jnp.zeros(p)  # one Newton step is exact for a quadratic objective
        theta_map = theta0 - jnp.linalg.solve(jax.hessian(neg_log_joint)(theta0), jax.grad(neg_log_joint)(theta0))
        jac = jax.jacrev(outputs)(theta_map)  # [n, k, p]
        hess = jax.vmap(jax.hessian(row_nll))(outputs(theta_map), y)  # [n, k, k]
        precision = ggn_precision(jac, hess, lam)
        draws = laplace_samples(ks, theta_map, precision_cholesky(precision), 40_000)
        return theta_map, precision, draws.mean(0), jnp.cov(draws.T)

    theta_map, precision, draw_mean, draw_cov = laplace()

    exact_precision = jnp.einsum("nkp,nkq->pq", x, x) / sigma**2 + lam * jnp.eye(p)
    exact_mean = jnp.linalg.solve(exact_precision, jnp.einsum("nkp,nk->p", x, y) / sigma**2)
    np.testing.assert_allclose(precision, exact_precision, rtol=1e-5, atol=1e-4)
    np.testing.assert_allclose(theta_map, exact_mean, rtol=1e-4, atol=1e-5)

    exact_cov = jnp.linalg.inv(exact_precision)
    sd = jnp.sqrt(jnp.diag(exact_cov))
    assert bool(jnp.all(jnp.abs(draw_mean - exact_mean) < 5 * sd / np.sqrt(40_000)))
    np.testing.assert_allclose(draw_cov, exact_cov, atol=0.05 * float(jnp.max(jnp.diag(exact_cov))))


def test_laplace_logistic_regression_precision_is_the_analytic_hessian():
    """Linear reward r(s) = w·s with the BT likelihood: GGN = Hessian = Xᵀ diag(p(1−p)) X + λI."""
    beta, lam = 0.7, 2.0
    data = random_pairs(jax.random.key(3), 40, obs_dim=3)
    true_w = jnp.array([1.0, -2.0, 0.5])
    logits_true = beta * (data.xa.sum(1) - data.xb.sum(1)) @ true_w
    data = data._replace(y=jax.random.bernoulli(jax.random.key(4), jax.nn.sigmoid(logits_true)).astype(jnp.float32))
    padded = make_buffer(data, 50).pairs  # 10 padding rows (w = 0) must not count

    def logit_fn(w, pair):
        return beta * (jnp.sum(pair.ma[:, None] * pair.xa, 0) - jnp.sum(pair.mb[:, None] * pair.xb, 0)) @ w

    def neg_log_joint(w):
        l = jax.vmap(logit_fn, (None, 0))(w, padded)
        ll = padded.y * jax.nn.log_sigmoid(l) + (1 - padded.y) * jax.nn.log_sigmoid(-l)
        return -jnp.sum(padded.w * ll) + 0.5 * lam * jnp.sum(w**2)

    @jax.jit
    def newton_then_laplace():
        def newton(w, _):  # Newton to machine precision
            return w - jnp.linalg.solve(jax.hessian(neg_log_joint)(w), jax.grad(neg_log_joint)(w)), None

        w, _ = jax.lax.scan(newton, jnp.zeros(3), None, length=30)
        jac, hess = bt_curvature(logit_fn, w, padded)
        return w, jax.grad(neg_log_joint)(w), ggn_precision(jac, hess, lam), jax.hessian(neg_log_joint)(w)

    w, grad, precision, hessian = newton_then_laplace()
    assert float(jnp.max(jnp.abs(grad))) < 1e-3

    xd = beta * (data.xa.sum(1) - data.xb.sum(1))  # [n, 3]
    p = jax.nn.sigmoid(xd @ w)
    analytic = xd.T @ (xd * (p * (1 - p))[:, None]) + lam * jnp.eye(3)
    np.testing.assert_allclose(precision, analytic, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(precision, hessian, rtol=1e-4, atol=1e-4)


def test_laplace_mlp_ggn_matches_dense_jacobian_and_state():
    """On the reward MLP: vmap-of-grad GGN = Jᵀ diag(w σ') J + λI from a dense Jacobian,
    and the state's Cholesky factor is that of Λ at the trained parameters."""
    beta, lam = BETA, 1000.0
    b = built("laplace")
    state = b.init(jax.random.key(6), random_pairs(jax.random.key(5), WARM_N), CAPACITY)
    state, _ = b.update(jax.random.key(7), state, row(random_pairs(jax.random.key(8), 1), 0))
    theta, pairs = state.params, state.buffer.pairs

    @jax.jit
    def both(theta, pairs):
        jac_dense = jax.jacfwd(lambda t: pair_logits(MODEL, t, pairs, beta))(theta)  # [capacity, P]
        prob = pair_probs(MODEL, theta, pairs, beta)
        expected = jac_dense.T @ (jac_dense * (pairs.w * prob * (1 - prob))[:, None]) + lam * jnp.eye(MODEL.num_params)
        jac, hess = bt_curvature(lambda t, pr: pair_logits(MODEL, t, pr, beta), theta, pairs)
        return ggn_precision(jac, hess, lam), expected

    ggn, expected = both(theta, pairs)
    np.testing.assert_allclose(ggn, expected, rtol=1e-4, atol=1e-2)
    # default low-rank factor: the same full P x P precision, exactly
    np.testing.assert_allclose(lowrank_precision(state.posterior), expected, rtol=1e-4, atol=1e-2)
    dense = make_method("laplace", MODEL, beta=BETA, curvature="dense", **{k: v for k, v in SHARED_OVERRIDES["laplace"].items() if k != "curvature"})
    dstate = dense.init(jax.random.key(6), random_pairs(jax.random.key(5), WARM_N), CAPACITY)
    dstate, _ = dense.update(jax.random.key(7), dstate, row(random_pairs(jax.random.key(8), 1), 0))
    np.testing.assert_allclose(dstate.params, theta, rtol=1e-6, atol=1e-6)  # same training
    np.testing.assert_allclose(dstate.posterior.chol @ dstate.posterior.chol.T, expected, rtol=1e-4, atol=1e-2)


def test_laplace_lowrank_factor_samples_the_inverse_precision():
    """Λ = Σ_i h_i J_iᵀJ_i + λI with n < P (one padding row h = 0): the factor rebuilds Λ and
    its draws have covariance Λ⁻¹ (dense inverse as the reference)."""
    n, p, lam = 6, 9, 2.5
    kj, kh, ks = jax.random.split(jax.random.key(11), 3)
    jac = jax.random.normal(kj, (n, 1, p))
    hess = jax.random.uniform(kh, (n, 1, 1), minval=0.1, maxval=2.0).at[-1].set(0.0)
    factor = lowrank_factor(jac, hess, lam)
    exact = ggn_precision(jac, hess, lam)
    np.testing.assert_allclose(lowrank_precision(factor), exact, rtol=1e-5, atol=1e-5)
    mean = jnp.arange(p, dtype=jnp.float32)
    draws = lowrank_samples(ks, mean, factor, 200_000)
    cov = jnp.linalg.inv(exact)
    np.testing.assert_allclose(draws.mean(0), mean, atol=5 * float(jnp.sqrt(jnp.max(jnp.diag(cov)))) / np.sqrt(200_000))
    np.testing.assert_allclose(jnp.cov(draws.T), cov, atol=0.02 * float(jnp.max(jnp.diag(cov))))


