"""Last-layer NUTS against a conjugate posterior; the last-layer design."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from testkit import MODEL, SEG_LEN, random_pairs
from prefekf.maths.reward_model import bt_loss, pair_logits
from prefekf.posteriors.llmcmc import last_layer_design, last_layer_logdensity, run_nuts



def _conjugate_problem():
    """Gaussian likelihood on fixed features with a Gaussian prior: analytic posterior."""
    n, d, noise, prior_std = 25, 3, 0.8, 1.5
    kg, ke = jax.random.split(jax.random.key(7))
    g = jax.random.normal(kg, (n, d))
    y = g @ jnp.array([0.5, -1.0, 2.0]) + noise * jax.random.normal(ke, (n,))

    def logdensity(phi):
        return -0.5 * jnp.sum((y - g @ phi) ** 2) / noise**2 - 0.5 * jnp.sum(phi**2) / prior_std**2

    precision = g.T @ g / noise**2 + jnp.eye(d) / prior_std**2
    cov = jnp.linalg.inv(precision)
    return logdensity, cov @ (g.T @ y) / noise**2, cov


def _assert_moments(samples, mean, cov):
    n_eff = samples.shape[0] / 3  # conservative for NUTS on a Gaussian
    sd = jnp.sqrt(jnp.diag(cov))
    z = jnp.abs(samples.mean(0) - mean) / (sd / np.sqrt(n_eff))
    assert bool(jnp.all(z < 5)), z
    np.testing.assert_allclose(samples.var(0), jnp.diag(cov), rtol=0.2)


def test_nuts_matches_conjugate_posterior_after_full_and_step_size_warmup():
    logdensity, mean, cov = _conjugate_problem()
    run = jax.jit(run_nuts, static_argnums=(1, 3, 4))
    res = run(jax.random.key(8), logdensity, jnp.zeros(3), 300, 3000)
    assert res.samples.shape == (3000, 3)
    assert 0.6 < float(res.acceptance_rate) < 0.99 and int(res.num_divergent) == 0
    _assert_moments(res.samples, mean, cov)
    # the per-update path: resume from the last position, re-tune only the step size
    res2 = jax.jit(run_nuts, static_argnums=(1, 3, 4))(
        jax.random.key(9), logdensity, res.position, 20, 3000, step_size=res.step_size, inverse_mass_matrix=res.inverse_mass_matrix
    )
    _assert_moments(res2.samples, mean, cov)
    np.testing.assert_array_equal(res2.inverse_mass_matrix, res.inverse_mass_matrix)


def test_last_layer_design_reproduces_pair_logits():
    theta = MODEL.init(jax.random.key(10))
    pairs = random_pairs(jax.random.key(11), 7)._replace(ma=jnp.ones((7, SEG_LEN)).at[:, -2:].set(0.0))
    start, stop = MODEL.last_layer_slice
    design = last_layer_design(MODEL, theta, pairs, 3.0)
    assert design.shape == (7, stop - start)
    np.testing.assert_allclose(design @ theta[start:], pair_logits(MODEL, theta, pairs, 3.0), rtol=1e-5, atol=1e-5)
    logdensity = last_layer_logdensity(design, pairs.y, pairs.w, 2.0)
    expected = -7 * bt_loss(MODEL, theta, pairs, 3.0) - 0.5 * jnp.sum(theta[start:] ** 2) / 4.0
    np.testing.assert_allclose(logdensity(theta[start:]), expected, rtol=1e-5)


