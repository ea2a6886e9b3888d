"""PreferenceEKF against closed forms and independent references (a float64 NumPy iterated
EKF, the textbook Kalman update); the subspace constructions."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from prefekf.maths.linalg import joseph_update
from prefekf.maths.reward_model import LabelledPairs, RewardMLP, pair_probs
from prefekf.posteriors.subspace_ekf import EKFConfig, EKFState, iterated_update, make_ekf, predict
from prefekf.posteriors.subspace import SGDConfig, energy_rank, kept_sgd_iterates, random_subspace, sgd_iterates, svd_subspace


def _rand_spd(rng, d, scale=1.0):
    a = rng.normal(size=(d, d))
    return scale * (a @ a.T / d + 0.1 * np.eye(d))


def _pairs(key, n, length=6, dim=3):
    ks = jax.random.split(key, 3)
    return LabelledPairs(
        jax.random.normal(ks[0], (n, length, dim)), jnp.ones((n, length)),
        jax.random.normal(ks[1], (n, length, dim)), jnp.ones((n, length)),
        jax.random.bernoulli(ks[2], 0.5, (n,)).astype(jnp.float32), jnp.ones((n,)),
    )


def _kalman(mu, sigma, c, b, y, v):
    """Exact Kalman update for the linear measurement y = c·z + b + N(0, v)."""
    s = c @ sigma @ c + v
    k = sigma @ c / s
    return mu + k * (y - c @ mu - b), sigma - np.outer(k, c @ sigma)


@pytest.mark.parametrize("n_linearize", [1, 2, 5])
def test_linear_measurement_equals_kalman(n_linearize):
    """Trap: an iterated EKF that feeds iteration k's posterior back in as the prior
    counts the label n times (n = 2 ≈ V/2). With a linear h every n must give exactly
    the one-step Kalman result."""
    rng = np.random.default_rng(0)
    d = 6
    with jax.enable_x64(True):
        mu, sigma = rng.normal(size=d), _rand_spd(rng, d)
        c, b, y, v = rng.normal(size=d), 0.3, 1.0, 0.07
        mean, cov, _ = iterated_update(jnp.asarray(mu), jnp.asarray(sigma), lambda z: jnp.dot(jnp.asarray(c), z) + b,
                                       jnp.asarray(y), v, n_linearize)
        mu_ref, sig_ref = _kalman(mu, sigma, c, b, y, v)
        np.testing.assert_allclose(np.asarray(mean), mu_ref, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(np.asarray(cov), sig_ref, rtol=1e-9, atol=1e-12)
        # The double-counting variant really differs (the test can fail):
        mu2, sig2 = _kalman(*_kalman(mu, sigma, c, b, y, v), c, b, y, v)
        assert np.max(np.abs(sig2 - sig_ref)) > 1e-3


def test_joseph_equals_standard_update():
    rng = np.random.default_rng(1)
    with jax.enable_x64(True):
        for k in (1, 2):
            d = 5
            sigma = _rand_spd(rng, d)
            h = rng.normal(size=(k, d))
            v = _rand_spd(rng, k, 0.1)
            gain = sigma @ h.T @ np.linalg.inv(h @ sigma @ h.T + v)
            std = (np.eye(d) - gain @ h) @ sigma
            jos = np.asarray(joseph_update(jnp.asarray(sigma), jnp.asarray(gain), jnp.asarray(h), jnp.asarray(v)))
            np.testing.assert_allclose(jos, std, rtol=1e-10, atol=1e-12)
            np.testing.assert_allclose(jos, jos.T, atol=0)
        # With a sub-optimal gain, Joseph stays PSD while the standard form need not.
        sigma = _rand_spd(rng, 4)
        h = rng.normal(size=(1, 4))
        gain = 3.0 * sigma @ h.T / (h @ sigma @ h.T + 0.07)
        jos = np.asarray(joseph_update(jnp.asarray(sigma), jnp.asarray(gain), jnp.asarray(h), jnp.full((1, 1), 0.07)))
        assert np.linalg.eigvalsh(jos).min() > -1e-12


def _numpy_iekf_logistic(mu, sigma, phi, y, v, n_iter):
    """Textbook Gauss–Newton iterated EKF (Bell & Cathey 1993; Murphy PML2 §8.3.2.2) for
    h(z) = σ(φ·z), written independently in float64 NumPy."""
    sig = lambda t: 1.0 / (1.0 + np.exp(-t))
    z = mu.copy()
    for _ in range(n_iter):
        hz = sig(phi @ z)
        H = hz * (1 - hz) * phi
        S = H @ sigma @ H + v
        K = sigma @ H / S
        z = mu + K * (y - hz - H @ (mu - z))
    P = (np.eye(len(mu)) - np.outer(K, H)) @ sigma
    return z, P


@pytest.mark.parametrize("n_iter", [1, 5])
def test_nonlinear_bt_step_matches_numpy_reference(n_iter):
    rng = np.random.default_rng(2)
    d = 8
    with jax.enable_x64(True):
        mu, sigma = 0.3 * rng.normal(size=d), _rand_spd(rng, d, 0.5)
        phi = 2.0 * rng.normal(size=d)
        y = 1.0 if phi @ mu < 0 else 0.0  # a surprising label: iterations matter
        mean, cov, _ = iterated_update(jnp.asarray(mu), jnp.asarray(sigma), lambda z: jax.nn.sigmoid(jnp.asarray(phi) @ z),
                                       jnp.asarray(y), 0.07, n_iter)
        z_ref, p_ref = _numpy_iekf_logistic(mu, sigma, phi, y, 0.07, n_iter)
        np.testing.assert_allclose(np.asarray(mean), z_ref, rtol=1e-9, atol=1e-11)
        np.testing.assert_allclose(np.asarray(cov), p_ref, rtol=1e-8, atol=1e-11)
    if n_iter == 5:  # relinearisation moved the estimate
        z1, _ = _numpy_iekf_logistic(mu, sigma, phi, y, 0.07, 1)
        assert np.max(np.abs(z1 - z_ref)) > 1e-4


def test_process_noise_is_applied():
    mean, cov = jnp.zeros(3), jnp.eye(3)
    _, cov_pred = predict(mean, cov, 1e-4)
    np.testing.assert_allclose(np.asarray(cov_pred), (1 + 1e-4) * np.eye(3), rtol=1e-6)
    model = RewardMLP(obs_dim=3, hidden=(8,))
    warm = _pairs(jax.random.key(0), 4)
    pair = jax.tree.map(lambda a: a[0], _pairs(jax.random.key(1), 1))
    outs = []
    for u in (1e-4, 0.0):
        ekf = make_ekf(model, EKFConfig(subspace_dim=6, process_var=u, sgd=SGDConfig(num_steps=40, burnin=0)))
        s = ekf.init(jax.random.key(2), warm, 0)
        s, _ = ekf.update(None, s, pair)
        outs.append(np.asarray(s.cov))
    assert np.max(np.abs(outs[0] - outs[1])) > 1e-5


def test_covariance_stays_symmetric_positive_definite():
    model = RewardMLP(obs_dim=3, hidden=(16, 16))
    ekf = make_ekf(model, EKFConfig(subspace_dim=20, sgd=SGDConfig(num_steps=60, burnin=0)))
    s = ekf.init(jax.random.key(0), _pairs(jax.random.key(0), 8), 0)
    upd = jax.jit(ekf.update)
    data = _pairs(jax.random.key(3), 60)
    for i in range(60):
        s, info = upd(None, s, jax.tree.map(lambda a: a[i], data))
    cov = np.asarray(s.cov, np.float64)
    assert np.array_equal(cov, cov.T)
    assert np.linalg.eigvalsh(cov).min() > 0
    assert np.all(np.isfinite(np.asarray(s.mean)))


@pytest.mark.parametrize("num_steps,burnin,thin", [(420, 20, 2), (2000, 20, 9), (12, 0, 1), (7, 6, 3), (30, 3, 5)])
def test_kept_sgd_iterates_are_the_kept_rows_of_all_iterates_bit_for_bit(num_steps, burnin, thin):
    """The subspaces' SGD holds only the iterates they keep; the same steps and keys as
    :func:`sgd_iterates`, so its kept rows and last iterate are the same numbers exactly
    (including a re-fit's thinning, 2,000 steps → every 9th, and a last step after the
    last kept iterate)."""
    model = RewardMLP(obs_dim=3, hidden=(16, 16))
    warm = _pairs(jax.random.key(0), 8)
    theta0 = model.init(jax.random.key(1))
    cfg = SGDConfig(num_steps=num_steps, burnin=burnin, thin=thin)
    every = np.asarray(jax.jit(lambda k: sgd_iterates(k, model, theta0, warm, cfg))(jax.random.key(2)))
    kept, last = jax.jit(lambda k: kept_sgd_iterates(k, model, theta0, warm, cfg))(jax.random.key(2))
    assert np.array_equal(np.asarray(kept), every[burnin::thin]) and np.array_equal(np.asarray(last), every[-1])


def test_svd_subspace_construction():
    model = RewardMLP(obs_dim=3, hidden=(16, 16))
    warm = _pairs(jax.random.key(0), 8)
    theta0 = model.init(jax.random.key(1))
    cfg = SGDConfig()  # paper numbers: 420 steps, drop 20, keep every other → 200 iterates
    it = sgd_iterates(jax.random.split(jax.random.key(2))[0], model, theta0, warm, cfg)  # svd_subspace splits its key
    assert it.shape == (420, model.num_params)
    sub = svd_subspace(jax.random.key(2), model, theta0, warm, 200, cfg)
    np.testing.assert_allclose(np.asarray(sub.offset), np.asarray(it[-1]))
    gram = np.asarray(sub.basis.T @ sub.basis)
    np.testing.assert_allclose(gram, np.eye(200), atol=2e-4)
    # the basis spans the kept iterates (uncentred SVD of a rank-200 matrix)
    kept = np.asarray(it[20::2])
    resid = kept - kept @ np.asarray(sub.basis) @ np.asarray(sub.basis).T
    assert np.linalg.norm(resid) / np.linalg.norm(kept) < 1e-3
    # d beyond the number of iterates: completed with orthogonal random directions
    big = svd_subspace(jax.random.key(2), model, theta0, warm, 230, cfg)
    np.testing.assert_allclose(np.asarray(big.basis.T @ big.basis), np.eye(230), atol=2e-4)


def test_centred_svd_subspace_is_the_iterates_principal_components():
    """``center=True``: the basis spans the top principal directions of the kept iterates,
    checked against a float64 NumPy SVD of the mean-subtracted iterates (projectors
    compared, so signs do not matter); the uncentred basis differs."""
    model = RewardMLP(obs_dim=3, hidden=(8,))
    warm = _pairs(jax.random.key(0), 8)
    theta0 = model.init(jax.random.key(1))
    cfg = SGDConfig(num_steps=60, burnin=10, thin=2, learning_rate=3e-2)
    it = np.asarray(sgd_iterates(jax.random.split(jax.random.key(2))[0], model, theta0, warm, cfg), np.float64)
    kept = it[10::2]
    centred = kept - kept.mean(0)
    _, sv, vt = np.linalg.svd(centred, full_matrices=False)
    k = 1 + int(np.argmax(sv[:6] / sv[1:7]))  # the largest gap among the leading directions
    assert sv[k - 1] > 2 * sv[k]  # so the top-k span is well defined in float32
    ref = vt[:k].T @ vt[:k]
    sub = svd_subspace(jax.random.key(2), model, theta0, warm, k, cfg, center=True)
    a = np.asarray(sub.basis, np.float64)
    np.testing.assert_allclose(a @ a.T, ref, atol=5e-3)
    np.testing.assert_allclose(np.asarray(sub.offset), it[-1], rtol=1e-6)  # θ* = last iterate either way
    unc = np.asarray(svd_subspace(jax.random.key(2), model, theta0, warm, k, cfg).basis, np.float64)
    assert np.abs(unc @ unc.T - ref).max() > 0.05
    # the option reaches the filter: init(key) splits key into (network, subspace) keys
    ekf = make_ekf(model, EKFConfig(subspace_dim=k, subspace_center=True, sgd=cfg))
    k_net, k_sub = jax.random.split(jax.random.key(9))
    direct = svd_subspace(k_sub, model, model.init(k_net), warm, k, cfg, center=True).basis
    np.testing.assert_allclose(np.asarray(ekf.init(jax.random.key(9), warm, 0).basis), np.asarray(direct), atol=1e-6)


def test_iterates_shaped_prior_is_the_iterates_variance_along_each_direction():
    """``prior_shape="iterates"``: the belief after the warm-up is N(0, W·diag(f)) with
    f_j = d·s_j / Σ s, s_j the variance of the kept SGD iterates along basis column j,
    checked against a float64 NumPy computation from the same iterates and basis; the
    trace stays d·W; the default is the paper's W·I."""
    model = RewardMLP(obs_dim=3, hidden=(8,))
    warm = _pairs(jax.random.key(0), 8)
    cfg = SGDConfig(num_steps=60, burnin=10, thin=2, learning_rate=3e-2)
    d, w = 12, 0.07
    shaped = make_ekf(model, EKFConfig(subspace_dim=d, sgd=cfg, prior_shape="iterates"))
    k_net, k_sub = jax.random.split(jax.random.key(9))
    it = np.asarray(sgd_iterates(jax.random.split(k_sub)[0], model, model.init(k_net), warm, cfg), np.float64)
    s0 = shaped.init(jax.random.key(9), warm, 0)
    a = np.asarray(s0.basis, np.float64)
    coords = it[10::2] @ a
    spread = ((coords - coords.mean(0)) ** 2).mean(0)
    ref = np.maximum(d * spread / spread.sum(), 1e-4) * w
    np.testing.assert_allclose(np.asarray(s0.cov, np.float64), np.diag(ref), rtol=2e-3, atol=1e-9)
    assert abs(np.trace(np.asarray(s0.cov, np.float64)) - d * w) < 1e-3 * d * w
    assert ref.max() / ref.min() > 10  # the shape is far from isotropic here
    plain = make_ekf(model, EKFConfig(subspace_dim=d, sgd=cfg)).init(jax.random.key(9), warm, 0)
    np.testing.assert_allclose(np.asarray(plain.cov), w * np.eye(d), rtol=1e-6)
    np.testing.assert_array_equal(np.asarray(plain.basis), np.asarray(s0.basis))  # only the prior changes
    # a random basis is shaped by the same rule (its SGD ran for θ*)
    rnd = make_ekf(model, EKFConfig(subspace_dim=d, subspace="random", sgd=cfg, prior_shape="iterates"))
    assert abs(np.trace(np.asarray(rnd.init(jax.random.key(9), warm, 0).cov)) - d * w) < 1e-3 * d * w
    with pytest.raises(ValueError, match="prior_shape"):
        EKFConfig(prior_shape="wide")


def test_subspace_rank_by_energy():
    """r = smallest count of leading squared singular values reaching the energy fraction
    (hand values), and the basis keeps exactly r non-zero columns."""
    sv = jnp.asarray([3.0, 2.0, 1.0])  # squares 9, 4, 1 of 14: cumulative 0.643, 0.929, 1
    assert [int(energy_rank(sv, e)) for e in (0.5, 0.643, 0.65, 0.9, 0.93, 1.0)] == [1, 2, 2, 2, 3, 3]
    model = RewardMLP(obs_dim=3, hidden=(8,))
    warm = _pairs(jax.random.key(0), 8)
    theta0 = model.init(jax.random.key(1))
    cfg = SGDConfig(num_steps=60, burnin=10, learning_rate=3e-2)
    kept = np.asarray(sgd_iterates(jax.random.split(jax.random.key(2))[0], model, theta0, warm, cfg), np.float64)[10::2]
    s = np.linalg.svd(kept - kept.mean(0), compute_uv=False)
    r_ref = int(np.searchsorted(np.cumsum(s**2) / np.sum(s**2), 0.99) + 1)
    sub = svd_subspace(jax.random.key(2), model, theta0, warm, 12, cfg, center=True, energy=0.99)
    norms = np.linalg.norm(np.asarray(sub.basis), axis=0)
    assert 1 <= r_ref < 12
    np.testing.assert_allclose(norms[:r_ref], 1.0, rtol=1e-4)
    np.testing.assert_array_equal(norms[r_ref:], 0.0)
    with pytest.raises(ValueError, match="subspace_energy"):
        EKFConfig(subspace_energy=1.5)


def test_random_subspace_and_no_warmup_mode():
    model = RewardMLP(obs_dim=3, hidden=(16,))
    theta0 = model.init(jax.random.key(1))
    empty = jax.tree.map(lambda a: a[:0], _pairs(jax.random.key(0), 1))
    sub = random_subspace(jax.random.key(3), model, theta0, empty, 12)
    np.testing.assert_allclose(np.linalg.norm(np.asarray(sub.basis), axis=0), 1.0, rtol=1e-5)
    np.testing.assert_array_equal(np.asarray(sub.offset), np.asarray(theta0))
    ekf = make_ekf(model, EKFConfig(subspace_dim=12, subspace="svd"))  # svd impossible without data → random
    s = ekf.init(jax.random.key(4), empty, 0)
    np.testing.assert_allclose(np.linalg.norm(np.asarray(s.basis), axis=0), 1.0, rtol=1e-5)


def test_sampling_moments_and_update_determinism():
    model = RewardMLP(obs_dim=3, hidden=(8,))
    ekf = make_ekf(model, EKFConfig(subspace_dim=5, sgd=SGDConfig(num_steps=40, burnin=0)))
    s = ekf.init(jax.random.key(0), _pairs(jax.random.key(0), 4), 0)
    pair = jax.tree.map(lambda a: a[1], _pairs(jax.random.key(1), 2))
    s1, _ = ekf.update(jax.random.key(7), s, pair)
    s2, _ = ekf.update(jax.random.key(8), s, pair)  # deterministic: key unused
    np.testing.assert_array_equal(np.asarray(s1.mean), np.asarray(s2.mean))
    th = ekf.sample(jax.random.key(3), s1, 20000)
    z = np.linalg.lstsq(np.asarray(s1.basis), (np.asarray(th) - np.asarray(s1.offset)).T, rcond=None)[0].T
    np.testing.assert_allclose(z.mean(0), np.asarray(s1.mean), atol=0.02)
    np.testing.assert_allclose(np.cov(z.T), np.asarray(s1.cov), atol=0.01)


def _numpy_iekf(mu, sigma, p_fn, g_fn, y, n_iter, v, two_vector):
    """Textbook iterated EKF (Bell & Cathey 1993) with a Joseph-form covariance, in float64
    NumPy. ``two_vector``: the paper's measurement y₂ = (y, 1 − y) with h₂(z) = (p, 1 − p),
    H₂ = (g, −g) ``[2, d]`` and noise V·I₂ (paper appendix "EKF with Bradley-Terry
    Likelihood", |y| = 2), written out with the 2×2 innovation covariance; otherwise the
    scalar measurement y with noise v."""
    d = len(mu)
    z = mu.copy()
    for _ in range(n_iter):
        p, g = p_fn(z), g_fn(z)
        if two_vector:
            H, h, yy, R = np.stack([g, -g]), np.array([p, 1.0 - p]), np.array([y, 1.0 - y]), v * np.eye(2)
        else:
            H, h, yy, R = g[None, :], np.array([p]), np.array([y]), np.array([[v]])
        S = H @ sigma @ H.T + R                      # [2, 2] (or [1, 1])
        K = sigma @ H.T @ np.linalg.inv(S)           # [d, 2]
        z = mu + K @ (yy - h - H @ (mu - z))
    I_KH = np.eye(d) - K @ H
    return z, I_KH @ sigma @ I_KH.T + K @ R @ K.T


def _ekf_case(obs_var, label, **options):
    """A small EKF after init, in float64, one pair with a surprising ``label``, and the
    measurement p(z) and ∇p(z) of that pair (float64 NumPy callables)."""
    model = RewardMLP(obs_dim=3, hidden=(8,))
    ekf = make_ekf(model, EKFConfig(subspace_dim=6, obs_var=obs_var, sgd=SGDConfig(num_steps=40, burnin=0), **options))
    state = ekf.init(jax.random.key(0), _pairs(jax.random.key(0), 4), 0)
    pair = jax.tree.map(lambda a: a[0], _pairs(jax.random.key(5), 1))
    f64 = lambda a: jnp.asarray(np.asarray(a, np.float64))
    state = jax.tree.map(f64, state)._replace(mean=f64(state.mean) + 0.1)
    pair = jax.tree.map(f64, pair)
    batched = jax.tree.map(lambda a: a[None], pair)
    p = lambda z: pair_probs(model, state.basis @ z + state.offset, batched, 1.0)[0]
    p_fn = lambda z: float(p(jnp.asarray(z)))
    g_fn = lambda z: np.asarray(jax.grad(p)(jnp.asarray(z)))
    y = label(p_fn(np.asarray(state.mean)))
    return ekf, state, pair._replace(y=jnp.asarray(y)), p_fn, g_fn, y


@pytest.mark.parametrize("obs_var", [0.07, 0.3])
def test_default_update_equals_the_papers_two_vector_update(obs_var):
    """The default path (scalar measurement, V/2) equals the paper's 2-vector update
    (p, 1 − p) with V·I₂, computed literally with its 2×2 innovation covariance: iterated
    relinearisation (n = 5) and Joseph covariance, on the network's real BT measurement."""
    with jax.enable_x64(True):
        ekf, state, pair, p_fn, g_fn, y = _ekf_case(obs_var, lambda p0: 0.0 if p0 > 0.5 else 1.0)
        new, _ = ekf.update(None, state, pair)
        mu, sigma = np.asarray(state.mean), np.asarray(state.cov) + 1e-4 * np.eye(6)  # predict: Σ + U
        z_ref, p_ref = _numpy_iekf(mu, sigma, p_fn, g_fn, y, 5, obs_var, two_vector=True)
        np.testing.assert_allclose(np.asarray(new.mean), z_ref, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(np.asarray(new.cov), p_ref, rtol=1e-9, atol=1e-12)
        # the old parameterisation (scalar V = obs_var) is a different, weaker update
        z_old, _ = _numpy_iekf(mu, sigma, p_fn, g_fn, y, 5, obs_var, two_vector=False)
        assert np.max(np.abs(z_old - z_ref)) > 1e-3 * np.max(np.abs(z_ref - mu))
        assert np.linalg.norm(z_old - mu) < np.linalg.norm(z_ref - mu)


def test_obs_var_014_reproduces_the_previous_scalar_007_update():
    """Today's behaviour before the fix (scalar measurement with V = 0.07) is obs_var=0.14."""
    with jax.enable_x64(True):
        ekf, state, pair, p_fn, g_fn, y = _ekf_case(0.14, lambda p0: 0.0 if p0 > 0.5 else 1.0)
        new, _ = ekf.update(None, state, pair)
        mu, sigma = np.asarray(state.mean), np.asarray(state.cov) + 1e-4 * np.eye(6)
        z_ref, p_ref = _numpy_iekf(mu, sigma, p_fn, g_fn, y, 5, 0.07, two_vector=False)
        np.testing.assert_allclose(np.asarray(new.mean), z_ref, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(np.asarray(new.cov), p_ref, rtol=1e-9, atol=1e-12)


def test_vb_noise_update_matches_a_numpy_reference():
    """``obs_noise="vb"``: a = a⁻ + ½, and n_vb rounds of (iterated update with V̂, then
    b = b⁻ + ½[(y − h(μ))² + HΣHᵀ], V̂ = b/a), from IG(a⁻, b⁻) with mean obs_var/2 —
    written out in float64 NumPy (Särkkä & Nummenmaa 2009)."""
    with jax.enable_x64(True):
        ekf, state, pair, p_fn, g_fn, y = _ekf_case(0.07, lambda p0: 0.0 if p0 > 0.5 else 1.0, obs_noise="vb",
                                                   obs_noise_count=8.0, vb_iters=3)
        a0, b0 = float(state.noise_a), float(state.noise_b)
        assert a0 == 4.0 and abs(b0 / a0 - 0.035) < 1e-8  # float32 init
        new, info = ekf.update(None, state, pair)
        mu, sigma = np.asarray(state.mean), np.asarray(state.cov) + 1e-4 * np.eye(6)
        a, v = a0 + 0.5, b0 / a0
        for _ in range(3):
            z, P = _numpy_iekf(mu, sigma, p_fn, g_fn, y, 5, v, two_vector=False)
            g = g_fn(z)
            b = b0 + 0.5 * ((y - p_fn(z)) ** 2 + g @ P @ g)
            v_used, v = v, b / a
        np.testing.assert_allclose(np.asarray(new.mean), z, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(np.asarray(new.cov), P, rtol=1e-9, atol=1e-12)
        assert float(new.noise_a) == a and abs(float(new.noise_b) - b) < 1e-12
        assert abs(float(info.obs_var) - 2 * v_used) < 1e-12
        assert b / a > b0 / a0  # a surprising label raises the noise estimate


def test_warmup_evidence_against_scipy_and_the_chosen_prior_variance():
    from scipy.stats import multivariate_normal

    from prefekf.posteriors.subspace_ekf import EVIDENCE_GRID, warmup_log_evidence

    rng = np.random.default_rng(4)
    n, d = 7, 4
    resid, jac = rng.normal(size=n) * 0.3, rng.normal(size=(n, d)) * 0.5
    grid = np.geomspace(1e-3, 10, 9)
    with jax.enable_x64(True):
        got = np.asarray(warmup_log_evidence(jnp.asarray(resid), jnp.asarray(jac), jnp.asarray(grid), 0.035))
    ref = [multivariate_normal(np.zeros(n), w * jac @ jac.T + 0.035 * np.eye(n)).logpdf(resid) for w in grid]
    np.testing.assert_allclose(got, ref, rtol=1e-10)
    # init with prior_var_mode="evidence": W = the grid point of highest evidence of the warm-up labels
    model = RewardMLP(obs_dim=3, hidden=(8,))
    warm = _pairs(jax.random.key(0), 6)
    ekf = make_ekf(model, EKFConfig(subspace_dim=5, prior_var_mode="evidence", sgd=SGDConfig(num_steps=40, burnin=0)))
    state = ekf.init(jax.random.key(1), warm, 0)
    basis, offset = np.asarray(state.basis, np.float64), np.asarray(state.offset, np.float64)
    with jax.enable_x64(True):
        w64 = jax.tree.map(lambda a: jnp.asarray(np.asarray(a, np.float64)), warm)
        h = lambda z: pair_probs(model, jnp.asarray(basis) @ z + jnp.asarray(offset), w64, 1.0)
        r = np.asarray(w64.y - h(jnp.zeros(5)))
        J = np.asarray(jax.jacrev(h)(jnp.zeros(5)))
    lo, hi, num = EVIDENCE_GRID
    cands = np.geomspace(lo, hi, num)
    ev = [multivariate_normal(np.zeros(6), w * J @ J.T + 0.035 * np.eye(6)).logpdf(r) for w in cands]
    np.testing.assert_allclose(np.asarray(state.cov), cands[int(np.argmax(ev))] * np.eye(5), rtol=1e-5)


def _refit_case(refit_every):
    model = RewardMLP(obs_dim=3, hidden=(8,))
    sgd = SGDConfig(num_steps=40, burnin=0)
    base = dict(subspace_dim=5, sgd=sgd)
    plain = make_ekf(model, EKFConfig(**base))
    refit = make_ekf(model, EKFConfig(**base, refit_every=refit_every, refit_steps=60))
    warm, new = _pairs(jax.random.key(0), 3), _pairs(jax.random.key(1), 4)
    return model, plain, refit, warm, new


def test_refit_reruns_the_warmup_on_every_label_held_and_filters_plainly_between():
    """refit_every = 2: label 1 is the plain EKF update; label 2 replaces the belief by the
    warm-up run afresh (same initial network, ``refit_sgd_config`` steps) on warm-up + both
    labels — checked against ``svd_subspace`` on the unpadded pairs — with the prior
    N(0, W·I); label 3 is the plain update from there."""
    from prefekf.posteriors.subspace_ekf import refit_sgd_config

    model, plain, refit, warm, new = _refit_case(2)
    refit_update, plain_update = jax.jit(refit.update), jax.jit(plain.update)
    s0, p0 = refit.init(jax.random.key(2), warm, 3 + 4), plain.init(jax.random.key(2), warm, 0)
    for a, b in zip(s0[:4], p0):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))  # same warm-up as the plain EKF
    assert int(s0.data.count) == 3 and float(s0.data.pairs.w.sum()) == 3
    row = lambda i: jax.tree.map(lambda a: a[i], new)
    s1, i1 = refit_update(jax.random.key(10), s0, row(0))
    q1, j1 = plain_update(jax.random.key(10), p0, row(0))
    for a, b in zip(s1[:4], q1):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(float(i1.innovation), float(j1.innovation), rtol=1e-6)
    assert int(s1.since_refit) == 1 and int(s1.data.count) == 4

    s2, _ = refit_update(jax.random.key(11), s1, row(1))
    held = jax.tree.map(lambda *a: jnp.concatenate(a), warm, jax.tree.map(lambda a: a[:2], new))
    sgd = refit_sgd_config(SGDConfig(num_steps=40, burnin=0), 60)
    assert (sgd.num_steps, sgd.burnin, sgd.thin) == (60, 0, 3)  # the warm-up keeps 20 iterates (40 steps, thin 2)
    ref = svd_subspace(jax.random.key(11), model, s0.theta0, held, 5, sgd, 1.0)
    np.testing.assert_allclose(np.asarray(s2.offset), np.asarray(ref.offset), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(np.abs(np.asarray(s2.basis)), np.abs(np.asarray(ref.basis)), rtol=1e-4, atol=1e-5)
    np.testing.assert_array_equal(np.asarray(s2.mean), np.zeros(5))
    np.testing.assert_allclose(np.asarray(s2.cov), 0.07 * np.eye(5))
    assert int(s2.since_refit) == 0 and int(s2.data.count) == 5
    assert not np.allclose(np.asarray(s2.offset), np.asarray(s1.offset))

    s3, _ = refit_update(jax.random.key(12), s2, row(2))
    q3, _ = plain_update(jax.random.key(12), EKFState(*s2[:4]), row(2))
    for a, b in zip(s3[:4], q3):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6, atol=1e-7)


def test_refit_compiles_once_is_deterministic_and_scores_exactly():
    """Under jit the re-fitting update traces once for both branches, gives the same state
    for the same keys, and the method says it re-bases (amortised scoring then redraws
    after a re-fit); combined with obs_noise='vb' it is refused."""
    from prefekf.common.fields import ConfigError

    _, plain, refit, warm, new = _refit_case(3)
    traces = []

    def upd(k, s, p):
        traces.append(None)
        return refit.update(k, s, p)

    init, update = jax.jit(refit.init, static_argnums=2), jax.jit(upd)

    def run():
        s = init(jax.random.key(4), warm, 7)
        for i in range(4):
            s, info = update(jax.random.fold_in(jax.random.key(5), i), s, jax.tree.map(lambda a: a[i], new))
            assert all(bool(jnp.isfinite(leaf)) for leaf in info)
        return s

    a, b = run(), run()
    assert len(traces) == 1
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    assert int(a.since_refit) == 1 and int(a.data.count) == 7
    assert all(bool(jnp.all(jnp.isfinite(leaf))) for leaf in jax.tree.leaves(a) if jnp.issubdtype(leaf.dtype, jnp.floating))
    assert refit.rebases and not plain.rebases and refit.sample(jax.random.key(0), a, 3).shape == (3, a.offset.shape[0])
    mean, cov, basis, offset = refit.subspace_gaussian(a)
    assert basis is a.basis and offset is a.offset
    with pytest.raises(ConfigError, match="refit_every"):
        EKFConfig(refit_every=5, obs_noise="vb")


def _numpy_moment_iekf(mu, sigma, phi, y, n_iter, floor=1e-3, scale=1.0, steps=(1.0, 0.5, 0.25, 0.125, 0.0625)):
    """Newton iterations on J(z) = ½(z − μ)ᵀΣ⁻¹(z − μ) − log p(y | σ(φ·z)) written as the
    iterated EKF with V_k = max(p_k(1 − p_k), floor)·scale and step halving (the first
    step length that does not increase J), in float64 NumPy with an explicit Σ⁻¹."""
    sig = lambda t: 1.0 / (1.0 + np.exp(-t))
    prec = np.linalg.inv(sigma)

    def J(z):
        p = np.clip(sig(phi @ z), 1e-7, 1 - 1e-7)
        return 0.5 * (z - mu) @ prec @ (z - mu) - (y * np.log(p) + (1 - y) * np.log1p(-p))

    z = mu.copy()
    for _ in range(n_iter):
        hz = sig(phi @ z)
        v = max(hz * (1 - hz), floor) * scale
        H = hz * (1 - hz) * phi
        K = sigma @ H / (H @ sigma @ H + v)
        cand = mu + K * (y - hz - H @ (mu - z))
        tries = [z + a * (cand - z) for a in steps]
        good = [t for t in tries if J(t) <= J(z)]
        z = good[0] if good else tries[-1]
    A = np.eye(len(mu)) - np.outer(K, H)
    return z, A @ sigma @ A.T + v * np.outer(K, K), v


@pytest.mark.parametrize("n_iter", [1, 3, 8])
def test_moment_matched_update_matches_a_float64_reference(n_iter):
    from prefekf.posteriors.subspace_ekf import moment_update

    rng = np.random.default_rng(7)
    d = 6
    with jax.enable_x64(True):
        mu, sigma = 0.2 * rng.normal(size=d), _rand_spd(rng, d, 0.6)
        phi = 1.5 * rng.normal(size=d)
        y = 1.0 if phi @ mu < 0 else 0.0
        mean, cov, (_, _, v) = moment_update(jnp.asarray(mu), jnp.asarray(sigma), lambda z: jax.nn.sigmoid(jnp.asarray(phi) @ z),
                                             jnp.asarray(y), n_iter, 1e-3, 1.0)
        z_ref, p_ref, v_ref = _numpy_moment_iekf(mu, sigma, phi, y, n_iter)
        np.testing.assert_allclose(np.asarray(mean), z_ref, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(np.asarray(cov), p_ref, rtol=1e-8, atol=1e-12)
        assert float(v) == pytest.approx(v_ref, rel=1e-12)


def test_moment_matched_update_converges_to_the_laplace_posterior():
    """With V = p(1 − p) the iterations are Newton's method on the Bernoulli log-likelihood
    plus the Gaussian prior: they converge to the MAP (found here by scipy in float64), and
    the Joseph covariance there is the Laplace covariance (Σ⁻¹ + p(1 − p) φφᵀ)⁻¹. This case
    (a surprising label, logit variance 27 along φ) makes undamped Newton cycle between two
    points; the line search breaks the cycle. The fixed V/2 = 0.035 lands elsewhere (the
    check can fail)."""
    from scipy.optimize import minimize

    from prefekf.posteriors.subspace_ekf import moment_update

    rng = np.random.default_rng(8)
    d = 5
    mu, sigma = 0.3 * rng.normal(size=d), _rand_spd(rng, d, 0.8)
    phi = 2.0 * rng.normal(size=d)
    y = 1.0 if phi @ mu < 0 else 0.0
    prec = np.linalg.inv(sigma)

    def neg_log_post(z):
        t = phi @ z
        return 0.5 * (z - mu) @ prec @ (z - mu) - (y * -np.logaddexp(0, -t) + (1 - y) * -np.logaddexp(0, t))

    z_map = minimize(neg_log_post, mu, method="BFGS", options={"gtol": 1e-12}).x
    p_map = 1.0 / (1.0 + np.exp(-phi @ z_map))
    cov_laplace = np.linalg.inv(prec + p_map * (1 - p_map) * np.outer(phi, phi))
    with jax.enable_x64(True):
        h = lambda z: jax.nn.sigmoid(jnp.asarray(phi) @ z)
        mean, cov, _ = moment_update(jnp.asarray(mu), jnp.asarray(sigma), h, jnp.asarray(y), 40, 1e-12, 1.0)
        np.testing.assert_allclose(np.asarray(mean), z_map, rtol=1e-6, atol=1e-8)
        np.testing.assert_allclose(np.asarray(cov), cov_laplace, rtol=1e-5, atol=1e-9)
        fixed, _, _ = iterated_update(jnp.asarray(mu), jnp.asarray(sigma), h, jnp.asarray(y), 0.035, 30)
        assert np.max(np.abs(np.asarray(fixed) - z_map)) > 1e-2


def test_moment_matched_filter_reports_its_noise_and_refits():
    model = RewardMLP(obs_dim=3, hidden=(8,))
    warm = _pairs(jax.random.key(0), 4)
    pair = jax.tree.map(lambda a: a[0], _pairs(jax.random.key(1), 1))
    cfg = EKFConfig(subspace_dim=6, obs_noise="moment", sgd=SGDConfig(num_steps=40, burnin=0))
    ekf = make_ekf(model, cfg)
    s = ekf.init(jax.random.key(2), warm, 0)
    s2, info = jax.jit(ekf.update)(None, s, pair)
    p = float(info.predicted_prob)
    assert 2e-3 <= float(info.obs_var) <= 0.5 + 1e-6 and np.all(np.isfinite(np.asarray(s2.cov)))
    fixed = make_ekf(model, EKFConfig(subspace_dim=6, sgd=SGDConfig(num_steps=40, burnin=0)))
    s3, _ = fixed.update(None, fixed.init(jax.random.key(2), warm, 0), pair)
    assert not np.allclose(np.asarray(s2.mean), np.asarray(s3.mean))  # the noise model matters
    assert 0.0 < p < 1.0
    refit = make_ekf(model, EKFConfig(subspace_dim=6, obs_noise="moment", refit_every=2, refit_steps=20,
                                      sgd=SGDConfig(num_steps=40, burnin=0)))
    r = refit.init(jax.random.key(2), warm, 8)
    r, rinfo = jax.jit(refit.update)(jax.random.key(3), r, pair)
    assert hasattr(rinfo, "obs_var") and int(r.since_refit) == 1


@pytest.mark.parametrize("obs_noise", ["fixed", "moment"])
def test_prior_curvature_is_the_sequential_kalman_covariance_of_the_warmup(obs_noise):
    """``prior_curvature``: the initial covariance is (W⁻¹ + Σ g gᵀ / V)⁻¹ at θ*; checked
    against sequential rank-one Kalman covariance updates over the warm-up pairs (the
    covariance of a linearised measurement does not depend on the labels), in float64
    NumPy, with a padded row (w = 0) that must add nothing."""
    from prefekf.posteriors.subspace_ekf import moment_variance

    model = RewardMLP(obs_dim=3, hidden=(8,))
    warm = _pairs(jax.random.key(0), 5)
    warm = warm._replace(w=jnp.asarray([1.0, 1.0, 0.0, 1.0, 1.0]))
    cfg = EKFConfig(subspace_dim=6, obs_noise=obs_noise, prior_curvature=True, sgd=SGDConfig(num_steps=40, burnin=0))
    with jax.enable_x64(True):
        ekf = make_ekf(model, cfg)
        s = ekf.init(jax.random.key(2), jax.tree.map(lambda a: jnp.asarray(a, jnp.float64) if a.dtype == jnp.float32 else a, warm), 0)
        plain = make_ekf(model, EKFConfig(subspace_dim=6, obs_noise=obs_noise, sgd=SGDConfig(num_steps=40, burnin=0)))
        s0 = plain.init(jax.random.key(2), jax.tree.map(lambda a: jnp.asarray(a, jnp.float64) if a.dtype == jnp.float32 else a, warm), 0)
        np.testing.assert_array_equal(np.asarray(s.basis), np.asarray(s0.basis))  # same fit, only the covariance differs
        h = lambda z: pair_probs(model, s.basis @ z + s.offset, warm, 1.0)
        z0 = jnp.zeros(6, jnp.float64)
        p0, jac = np.asarray(h(z0)), np.asarray(jax.jacrev(h)(z0))
    var = np.asarray(moment_variance(jnp.asarray(p0), 1e-3, 1.0)) if obs_noise == "moment" else np.full(5, 0.035)
    P = 0.07 * np.eye(6)
    for g, v, w in zip(jac, var, np.asarray(warm.w)):
        if w > 0:
            P = P - np.outer(P @ g, g @ P) / (g @ P @ g + v)
    np.testing.assert_allclose(np.asarray(s.cov), P, rtol=2e-5, atol=1e-9)  # the fit itself runs in float32
    assert np.max(np.abs(np.asarray(s0.cov) - P)) > 1e-4  # the plain prior ignores the warm-up's curvature


def test_a_warm_started_refit_runs_sgd_from_the_posterior_mean():
    """``refit_start="mean"``: the re-fit's SGD starts at A μ + θ* of the belief that has
    just filtered the label (checked against ``svd_subspace`` from that point on every label
    held), where ``"init"`` starts at the network's initialisation."""
    from prefekf.posteriors.subspace_ekf import refit_sgd_config

    model = RewardMLP(obs_dim=3, hidden=(8,))
    sgd = SGDConfig(num_steps=40, burnin=0)
    plain = make_ekf(model, EKFConfig(subspace_dim=5, sgd=sgd))
    warm_refit = make_ekf(model, EKFConfig(subspace_dim=5, sgd=sgd, refit_every=1, refit_steps=30, refit_start="mean"))
    warm, new = _pairs(jax.random.key(0), 3), _pairs(jax.random.key(1), 2)
    row = jax.tree.map(lambda a: a[0], new)
    s0 = warm_refit.init(jax.random.key(2), warm, 3 + 2)
    s1, _ = jax.jit(warm_refit.update)(jax.random.key(10), s0, row)
    filtered, _ = plain.update(None, EKFState(*s0[:4]), row)
    start = filtered.basis @ filtered.mean + filtered.offset
    held = jax.tree.map(lambda *a: jnp.concatenate(a), warm, jax.tree.map(lambda a: a[:1], new))
    ref = svd_subspace(jax.random.key(10), model, start, held, 5, refit_sgd_config(sgd, 30), 1.0)
    np.testing.assert_allclose(np.asarray(s1.offset), np.asarray(ref.offset), rtol=1e-5, atol=1e-6)
    from_init = svd_subspace(jax.random.key(10), model, s0.theta0, held, 5, refit_sgd_config(sgd, 30), 1.0)
    assert np.max(np.abs(np.asarray(from_init.offset) - np.asarray(ref.offset))) > 1e-3  # the start matters


def test_adam_warmup_iterates_follow_the_textbook_adam_update():
    """``sgd.optimizer="adam"``: each iterate is Kingma & Ba's update (β₁ 0.9, β₂ 0.999,
    ε 1e-8, bias-corrected) of the minibatch gradient, written out in float64 NumPy here
    with the same minibatch draws (one key per step, drawn with replacement)."""
    from prefekf.maths.reward_model import bt_loss

    model = RewardMLP(obs_dim=3, hidden=(8,))
    warm = _pairs(jax.random.key(0), 6)
    theta0 = model.init(jax.random.key(1))
    cfg = SGDConfig(optimizer="adam", learning_rate=1e-2, batch_size=4, num_steps=12, burnin=0, thin=1)
    key = jax.random.key(2)
    it = np.asarray(sgd_iterates(key, model, theta0, warm, cfg, beta=0.5), np.float64)
    theta, m, v = np.asarray(theta0, np.float64), 0.0, 0.0
    probs = warm.w / jnp.sum(warm.w)
    for t, k in enumerate(jax.random.split(key, cfg.num_steps), start=1):
        idx = jax.random.choice(k, warm.y.shape[0], (cfg.batch_size,), p=probs)
        batch = jax.tree.map(lambda a: a[idx], warm)
        g = np.asarray(jax.grad(bt_loss, argnums=1)(model, jnp.asarray(theta, jnp.float32), batch, 0.5), np.float64)
        m = 0.9 * m + 0.1 * g
        v = 0.999 * v + 0.001 * g**2
        theta = theta - 1e-2 * (m / (1 - 0.9**t)) / (np.sqrt(v / (1 - 0.999**t)) + 1e-8)
        np.testing.assert_allclose(it[t - 1], theta, rtol=1e-4, atol=1e-5)
    sgd = np.asarray(sgd_iterates(key, model, theta0, warm, SGDConfig(learning_rate=1e-2, batch_size=4, num_steps=12, burnin=0)))
    assert not np.allclose(sgd[-1], it[-1])  # the option changes the optimiser


@pytest.mark.parametrize("subspace", ["random", "svd"])
def test_scale_direction_is_theta_star_itself(subspace):
    """``scale_direction``: the subspace's last column is θ* (the offset), so moving c along
    it gives exactly (1 + c)·θ*; the other columns are the construction's own."""
    model = RewardMLP(obs_dim=3, hidden=(8, 8))
    warm = _pairs(jax.random.key(0), 8)
    cfg = dict(subspace=subspace, subspace_dim=12, sgd=SGDConfig(num_steps=40, burnin=0))
    plain = make_ekf(model, EKFConfig(**cfg)).init(jax.random.key(1), warm, 10)
    scaled = make_ekf(model, EKFConfig(scale_direction=True, **cfg)).init(jax.random.key(1), warm, 10)
    np.testing.assert_array_equal(np.asarray(scaled.offset), np.asarray(plain.offset))
    np.testing.assert_array_equal(np.asarray(scaled.basis[:, :-1]), np.asarray(plain.basis[:, :-1]))
    z = np.zeros(12, np.float32)
    z[-1] = -0.3
    theta = np.asarray(scaled.basis, np.float64) @ z + np.asarray(scaled.offset, np.float64)
    np.testing.assert_allclose(theta, 0.7 * np.asarray(plain.offset, np.float64), rtol=1e-6, atol=1e-7)


def _numpy_reward(model: RewardMLP, theta: np.ndarray, x: np.ndarray) -> np.ndarray:
    """An independent float64 forward pass of the ReLU MLP (layout: weights [in, out], bias)."""
    h = x
    for i, (w, b, fan_in, fan_out) in enumerate(model.layer_slices):
        h = h @ theta[w:b].reshape(fan_in, fan_out) + theta[b : b + fan_out]
        if i < len(model.layer_slices) - 1:
            h = np.maximum(h, 0.0)
    return h[..., 0]


def test_scale_direction_last_layer_is_an_exact_output_scale():
    """``scale_layers="last"``: the last column is θ*'s output layer (zeros elsewhere), so
    θ* + c·column gives the reward (1 + c)·r_θ*(s) exactly — checked with a float64 NumPy
    forward pass — while ``"all"`` (θ* itself) does not for a 3-layer network."""
    model = RewardMLP(obs_dim=3, hidden=(8, 8))
    warm = _pairs(jax.random.key(0), 8)
    cfg = dict(subspace="random", subspace_dim=12, sgd=SGDConfig(num_steps=40, burnin=0))
    last = make_ekf(model, EKFConfig(scale_direction=True, scale_layers="last", **cfg)).init(jax.random.key(1), warm, 10)
    whole = make_ekf(model, EKFConfig(scale_direction=True, **cfg)).init(jax.random.key(1), warm, 10)
    offset = np.asarray(last.offset, np.float64)
    start, stop = model.last_layer_slice
    col = np.asarray(last.basis[:, -1], np.float64)
    np.testing.assert_array_equal(col[:start], 0.0)
    np.testing.assert_array_equal(col[start:stop], offset[start:stop])
    np.testing.assert_array_equal(np.asarray(last.basis[:, :-1]), np.asarray(whole.basis[:, :-1]))
    x = np.asarray(jax.random.normal(jax.random.key(2), (50, 3)), np.float64)
    r_star = _numpy_reward(model, offset, x)
    assert np.std(r_star) > 1e-3  # a non-trivial θ*
    for c in (-0.6, 0.25, 1.5):
        z = np.zeros(12)
        z[-1] = c
        np.testing.assert_allclose(_numpy_reward(model, np.asarray(last.basis, np.float64) @ z + offset, x),
                                   (1.0 + c) * r_star, rtol=1e-9, atol=1e-12)
    z = np.zeros(12)
    z[-1] = 0.5
    whole_r = _numpy_reward(model, np.asarray(whole.basis, np.float64) @ z + offset, x)
    assert not np.allclose(whole_r, 1.5 * r_star, rtol=1e-3)  # rescaling every layer is not an output scale
