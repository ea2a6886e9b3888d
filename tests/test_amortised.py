"""Amortised scoring maths against closed forms, scipy and hand-computed values."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats
from scipy.special import logsumexp

from prefekf.maths.scoring.acquisition import ACQUISITIONS, disagreement, entropy, infogain
from prefekf.maths.scoring.amortised import (
    WEIGHTED_ACQUISITIONS,
    draw,
    effective_sample_size,
    gaussian_logpdf,
    importance_weights,
    init_cache,
    init_rolling,
    log_importance_weights,
    mixture_log_density,
    needs_redraw,
    reweight_or_redraw,
    rolling_step,
    weighted_disagreement,
    weighted_entropy,
    weighted_infogain,
    weighted_infogain_from_entropies,
    weighted_mean,
)
from prefekf.maths.linalg import sample_mvn


@jax.jit
def _weighted_all(p, w):
    """(InfoGain, disagreement, entropy, mean) of the weighted estimators, one compile."""
    return weighted_infogain(p, w), weighted_disagreement(p, w), weighted_entropy(p, w), weighted_mean(p, w)


@jax.jit
def _unweighted_all(p):
    return infogain(None, p), disagreement(None, p), entropy(None, p), jnp.mean(p, axis=1)


def _spd(rng, d, scale=1.0):
    a = rng.standard_normal((d, d))
    return (scale * (a @ a.T / d + 0.5 * np.eye(d))).astype(np.float32)


def _hb(p):
    return -(p * math.log2(p) + (1 - p) * math.log2(1 - p))


def test_gaussian_logpdf_matches_scipy():
    rng = np.random.default_rng(0)
    d = 6
    mean, cov = rng.standard_normal(d).astype(np.float32), _spd(rng, d)
    z = rng.standard_normal((7, d)).astype(np.float32)
    got = np.asarray(gaussian_logpdf(jnp.asarray(z), jnp.asarray(mean), jnp.asarray(cov), jitter=0.0))
    ref = stats.multivariate_normal(mean, cov).logpdf(z)
    np.testing.assert_allclose(got, ref, rtol=1e-5, atol=1e-4)


def test_draw_matches_sample_mvn_and_its_density():
    rng = np.random.default_rng(1)
    d = 5
    mean, cov = jnp.asarray(rng.standard_normal(d), jnp.float32), jnp.asarray(_spd(rng, d))
    key = jax.random.key(3)
    dr = draw(key, mean, cov, 9)
    np.testing.assert_allclose(np.asarray(dr.z), np.asarray(sample_mvn(key, mean, cov, 9)), rtol=1e-6, atol=1e-6)
    ref = stats.multivariate_normal(np.asarray(mean), np.asarray(cov) + 1e-6 * np.eye(d)).logpdf(np.asarray(dr.z))
    np.testing.assert_allclose(np.asarray(dr.log_q), ref, rtol=1e-5, atol=1e-4)


def test_equal_beliefs_give_uniform_weights():
    rng = np.random.default_rng(2)
    d, m = 200, 100
    mean, cov = jnp.asarray(0.1 * rng.standard_normal(d), jnp.float32), jnp.asarray(_spd(rng, d, 0.07))
    dr = draw(jax.random.key(0), mean, cov, m)
    w = importance_weights(dr, mean, cov)
    np.testing.assert_allclose(np.asarray(w), 1.0 / m, rtol=2e-3)
    assert float(effective_sample_size(w)) == pytest.approx(m, rel=1e-4)
    assert not bool(needs_redraw(w, 0.5))


def test_effective_sample_size_hand_values():
    assert float(effective_sample_size(jnp.array([1.0, 0.0, 0.0]))) == pytest.approx(1.0)
    assert float(effective_sample_size(jnp.array([0.5, 0.5]))) == pytest.approx(2.0)
    assert float(effective_sample_size(jnp.array([3.0, 1.0]))) == pytest.approx(16 / 10)  # unnormalised
    assert bool(needs_redraw(jnp.array([0.9, 0.05, 0.05]), 0.5))  # ESS 1.23 < 1.5


def test_weighted_moments_converge_to_target_gaussian():
    """Draws from N(μ_s, Σ_s), weighted to N(μ_t, Σ_t): E[z] and E[z zᵀ] → μ_t, Σ_t + μ_t μ_tᵀ."""
    rng = np.random.default_rng(4)
    d = 3
    mu_s, cov_s = jnp.zeros(d), jnp.asarray(_spd(rng, d))
    mu_t = jnp.asarray([0.4, -0.3, 0.2], jnp.float32)
    cov_t = 0.6 * cov_s  # posterior contracts, as after a label
    dr = draw(jax.random.key(5), mu_s, cov_s, 400_000)
    w = importance_weights(dr, mu_t, cov_t)
    z = np.asarray(dr.z, np.float64)
    wn = np.asarray(w, np.float64)
    mean_est = wn @ z
    second_est = (z * wn[:, None]).T @ z
    np.testing.assert_allclose(mean_est, np.asarray(mu_t), atol=0.01)
    np.testing.assert_allclose(second_est, np.asarray(cov_t) + np.outer(mu_t, mu_t), atol=0.02)
    assert np.max(np.abs(z.mean(0) - np.asarray(mu_t))) > 0.15  # unweighted draws are not the target


def test_weighted_probit_mean_matches_closed_form():
    """E_{N(μ,Σ)}[Φ(aᵀz + b)] = Φ((aᵀμ + b) / √(1 + aᵀΣa)), estimated from reweighted draws."""
    rng = np.random.default_rng(6)
    d = 4
    mu_s, cov_s = jnp.zeros(d), jnp.asarray(_spd(rng, d, 0.5))
    mu_t, cov_t = jnp.asarray(0.3 * rng.standard_normal(d), jnp.float32), 0.7 * cov_s
    a, b = rng.standard_normal((3, d)).astype(np.float32), np.array([0.1, -0.5, 0.8], np.float32)
    dr = draw(jax.random.key(7), mu_s, cov_s, 200_000)
    probs = jax.scipy.stats.norm.cdf(dr.z @ a.T + b).T  # [Q=3, M]
    est = np.asarray(weighted_mean(probs, importance_weights(dr, mu_t, cov_t)))
    mt, ct = np.asarray(mu_t), np.asarray(cov_t)
    exact = stats.norm.cdf((a @ mt + b) / np.sqrt(1 + np.einsum("qd,de,qe->q", a, ct, a)))
    np.testing.assert_allclose(est, exact, atol=4e-3)
    unweighted = np.asarray(jnp.mean(probs, axis=1))
    assert np.max(np.abs(unweighted - exact)) > 0.02  # reweighting is what makes it right


def test_weighted_scores_equal_unweighted_for_uniform_weights():
    p = jax.random.uniform(jax.random.key(8), (50, 20))
    for got, want in zip(_weighted_all(p, jnp.full((20,), 1 / 20)), _unweighted_all(p)):
        np.testing.assert_allclose(np.asarray(got), np.asarray(want), atol=1e-6)


def test_weighted_scores_hand_computed():
    # P = (0.9, 0.1), w̃ = (3/4, 1/4): P̄ = 0.7; I = H(0.7) − (¾H(0.9) + ¼H(0.1)) = H(0.7) − H(0.9)
    p = jnp.array([[0.9, 0.1], [1.0, 0.0], [0.3, 0.3]])
    ig, var, ent, mean = map(np.asarray, _weighted_all(p, jnp.array([0.75, 0.25])))
    np.testing.assert_allclose(ig, [_hb(0.7) - _hb(0.9), _hb(0.75), 0.0], atol=1e-6)
    np.testing.assert_allclose(var, [0.12, 0.1875, 0.0], atol=1e-6)  # ¾(0.2)² + ¼(0.6)² = 0.12
    np.testing.assert_allclose(ent, [_hb(0.7), _hb(0.75), _hb(0.3)], atol=1e-6)
    np.testing.assert_allclose(mean, [0.7, 0.75, 0.3], atol=1e-6)


def test_infogain_from_cached_entropies():
    from prefekf.maths.scoring.acquisition import binary_entropy

    p = jax.random.uniform(jax.random.key(12), (40, 8))
    w = jax.nn.softmax(jax.random.normal(jax.random.key(13), (8,)))
    got = jax.jit(weighted_infogain_from_entropies)(p, binary_entropy(p), w)
    np.testing.assert_allclose(np.asarray(got), np.asarray(_weighted_all(p, w)[0]), atol=1e-6)


def test_integer_weights_equal_duplicated_models():
    """w̃ = (2, 1, 3)/6 is the unweighted estimator on the columns repeated 2, 1, 3 times."""
    p = jax.random.uniform(jax.random.key(9), (30, 3))
    dup = jnp.repeat(p, jnp.array([2, 1, 3]), axis=1, total_repeat_length=6)
    for got, want in zip(_weighted_all(p, jnp.array([2.0, 1.0, 3.0]) / 6), _unweighted_all(dup)):
        np.testing.assert_allclose(np.asarray(got), np.asarray(want), atol=1e-6)
    names = [n for n in WEIGHTED_ACQUISITIONS if n != "random"]
    assert names == ["infogain", "disagreement", "entropy", "epig"]  # the registry maps to these estimators
    key = jax.random.key(4)  # EPIG: the same key draws the same target rows from both matrices
    np.testing.assert_allclose(np.asarray(WEIGHTED_ACQUISITIONS["epig"](key, p, jnp.array([2.0, 1.0, 3.0]) / 6)),
                               np.asarray(ACQUISITIONS["epig"](key, dup)), atol=1e-6)
    np.testing.assert_allclose(np.asarray(WEIGHTED_ACQUISITIONS["infogain"](None, p, jnp.full((3,), 1 / 3))),
                               np.asarray(infogain(None, p)), atol=1e-6)


def test_mixture_log_density_matches_scipy():
    rng = np.random.default_rng(10)
    d = 4
    means = rng.standard_normal((2, d)).astype(np.float32)
    covs = np.stack([_spd(rng, d), _spd(rng, d)])
    counts = np.array([30.0, 10.0], np.float32)
    z = rng.standard_normal((5, d)).astype(np.float32)
    got = np.asarray(mixture_log_density(jnp.asarray(z), jnp.asarray(means), jnp.asarray(covs), jnp.asarray(counts), jitter=0.0))
    comp = np.stack([stats.multivariate_normal(means[j], covs[j]).logpdf(z) for j in range(2)])
    ref = logsumexp(comp + np.log(counts / counts.sum())[:, None], axis=0)
    np.testing.assert_allclose(got, ref, rtol=1e-5, atol=1e-4)
    one = mixture_log_density(jnp.asarray(z), jnp.asarray(means), jnp.asarray(covs), jnp.array([5.0, 0.0]), jitter=0.0)
    np.testing.assert_allclose(np.asarray(one), comp[0], rtol=1e-5, atol=1e-4)  # empty group drops out


def test_log_weights_normalised_and_extreme_ratios_finite():
    d = 200
    mean, cov = jnp.zeros(d), 0.07 * jnp.eye(d)
    dr = draw(jax.random.key(11), mean, cov, 100)
    lw = log_importance_weights(dr, mean + 0.05, 0.01 * jnp.eye(d))  # far-off target: log ratios ~ 10²
    assert np.all(np.isfinite(np.asarray(lw)))
    assert float(jax.nn.logsumexp(lw)) == pytest.approx(0.0, abs=1e-5)


def test_reweight_or_redraw_keeps_or_redraws():
    d, m = 10, 50
    mean, cov = jnp.zeros(d), 0.07 * jnp.eye(d)
    probs_of_z = lambda z: jax.nn.sigmoid(z @ jnp.ones((d, 4))).T  # [Q=4, M]
    cache = init_cache(jax.random.key(0), mean, cov, m, probs_of_z)
    step = jax.jit(reweight_or_redraw, static_argnums=(4, 5))
    kept, _, redrawn = step(jax.random.key(1), cache, mean, cov, probs_of_z, 0.5)
    assert not bool(redrawn) and int(kept.age) == 1
    np.testing.assert_array_equal(np.asarray(kept.draws.z), np.asarray(cache.draws.z))
    far, w2, redrawn2 = step(jax.random.key(1), cache, mean + 1.0, 0.001 * jnp.eye(d), probs_of_z, 0.5)
    assert bool(redrawn2) and int(far.age) == 0
    np.testing.assert_allclose(np.asarray(w2), 1 / m)
    np.testing.assert_allclose(np.asarray(far.probs), np.asarray(probs_of_z(far.draws.z)), atol=1e-6)
    assert float(jnp.mean(far.draws.z)) == pytest.approx(1.0, abs=0.01)  # drawn from the new belief


def test_rolling_refresh_replaces_one_group_and_weights_by_the_mixture():
    d, m, r = 3, 12, 3
    rng = np.random.default_rng(14)
    probs_of_z = lambda z: jax.nn.sigmoid(z @ jnp.ones((d, 2))).T  # [Q=2, n]
    mean0, cov0 = jnp.zeros(d), jnp.asarray(_spd(rng, d))
    cache = init_rolling(jax.random.key(0), mean0, cov0, m, r, probs_of_z)
    same, w_same = rolling_step(jax.random.key(1), cache, mean0, cov0, probs_of_z)
    np.testing.assert_allclose(np.asarray(w_same), 1 / m, rtol=1e-4)  # one belief throughout: uniform
    mean1, cov1 = jnp.asarray([0.3, -0.2, 0.1], jnp.float32), 0.8 * cov0
    new, w = jax.jit(rolling_step, static_argnums=4)(jax.random.key(2), same, mean1, cov1, probs_of_z)
    np.testing.assert_array_equal(np.asarray(new.z[:4]), np.asarray(same.z[:4]))  # group 0 kept
    np.testing.assert_array_equal(np.asarray(new.z[8:]), np.asarray(cache.z[8:]))  # group 2 untouched
    assert not np.allclose(np.asarray(new.z[4:8]), np.asarray(same.z[4:8]))  # group 1 redrawn
    np.testing.assert_allclose(np.asarray(new.probs), np.asarray(probs_of_z(new.z)), atol=1e-6)
    # balance heuristic by scipy: groups 0, 2 from belief 0, group 1 from belief 1
    z = np.asarray(new.z, np.float64)
    c0, c1 = np.asarray(cov0) + 1e-6 * np.eye(d), np.asarray(cov1) + 1e-6 * np.eye(d)
    q = (2 / 3) * stats.multivariate_normal(np.zeros(d), c0).pdf(z) + (1 / 3) * stats.multivariate_normal(np.asarray(mean1), c1).pdf(z)
    ref = stats.multivariate_normal(np.asarray(mean1), c1).pdf(z) / q
    np.testing.assert_allclose(np.asarray(w), ref / ref.sum(), rtol=1e-4)
    assert int(new.step) == 2
    with pytest.raises(ValueError, match="groups"):
        init_rolling(jax.random.key(0), mean0, cov0, 10, 3, probs_of_z)


def test_rolling_refresh_keeps_entropies_of_its_probabilities_for_infogain():
    d, m, r = 3, 12, 4
    rng = np.random.default_rng(15)
    a = jnp.asarray(rng.normal(size=(d, 7)), jnp.float32)
    probs_of_z = lambda z: jax.nn.sigmoid(z @ a).T  # [Q=7, n]
    mean, cov = jnp.zeros(d), jnp.asarray(_spd(rng, d))
    cache = init_rolling(jax.random.key(0), mean, cov, m, r, probs_of_z, with_entropies=True)
    assert init_rolling(jax.random.key(0), mean, cov, m, r, probs_of_z).entropies is None
    step = jax.jit(rolling_step, static_argnums=4)
    for t in range(6):  # more steps than groups: every group refreshed at least once
        mean = mean + 0.1
        cache, w = step(jax.random.key(t + 1), cache, mean, 0.9 * cov, probs_of_z)
        p = np.asarray(cache.probs, np.float64)
        h = -(p * np.log2(p) + (1 - p) * np.log2(1 - p))  # bits, by hand
        np.testing.assert_allclose(np.asarray(cache.entropies), h, atol=1e-5)
        np.testing.assert_allclose(np.asarray(weighted_infogain_from_entropies(cache.probs, cache.entropies, w)),
                                   np.asarray(weighted_infogain(cache.probs, w)), atol=1e-6)
