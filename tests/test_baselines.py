"""The four Bayesian-deep-learning baselines (ensemble, dropout, Laplace, last-layer MCMC):
closed-form checks of their cores, "retrain on all data" behaviour, and one contract test
over every registered posterior method."""

from __future__ import annotations

import dataclasses
import functools
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from prefekf.models import LabelledPairs, RewardMLP, bt_loss, pair_logits, pair_probs
from prefekf.posteriors import METHODS, PosteriorMethod, make_method, reduced_compute
from prefekf.posteriors.dropout import _dropout_params
from prefekf.posteriors.ensemble import EnsembleConfig, _train_members
from prefekf.posteriors.laplace import (
    _bt_curvature,
    _ggn_precision,
    _laplace_samples,
    _lowrank_factor,
    _lowrank_precision,
    _lowrank_samples,
    _precision_cholesky,
)
from prefekf.posteriors.llmcmc import _last_layer_design, _last_layer_logdensity, _run_nuts
from prefekf.posteriors.training import append_pair, make_buffer, make_optimizer, sample_minibatch, train_steps

MODEL = RewardMLP(obs_dim=3, hidden=(8, 8))
SEG_LEN = 5


def random_pairs(key, n, seg_len=SEG_LEN, obs_dim=3, p_prefer=0.5) -> LabelledPairs:
    k1, k2, k3 = jax.random.split(key, 3)
    return LabelledPairs(
        xa=jax.random.normal(k1, (n, seg_len, obs_dim)),
        ma=jnp.ones((n, seg_len)),
        xb=jax.random.normal(k2, (n, seg_len, obs_dim)),
        mb=jnp.ones((n, seg_len)),
        y=jax.random.bernoulli(k3, p_prefer, (n,)).astype(jnp.float32),
        w=jnp.ones((n,)),
    )


def row(pairs: LabelledPairs, i: int) -> LabelledPairs:
    return jax.tree.map(lambda a: a[i], pairs)


def concat(*ps: LabelledPairs) -> LabelledPairs:
    return jax.tree.map(lambda *a: jnp.concatenate(a), *ps)


# One config per method for every MLP-level test below, built and jitted once per session
# (same shapes everywhere: 2 warm-up pairs, capacity 4), so the file compiles each method's
# init / update once. Learning rate and steps are raised so 3 labels are fitted tightly.
BETA = 1.5
WARM_N, CAPACITY = 2, 4
SHARED_OVERRIDES = {
    "ekf": dict(num_samples=6, subspace_dim=8),
    "ensemble": dict(num_members=3, learning_rate=1e-2, warmup_steps=300, update_steps=300),
    "dropout": dict(num_samples=6, learning_rate=1e-2, warmup_steps=300, update_steps=300),
    "laplace": dict(num_samples=6, learning_rate=1e-2, warmup_steps=300, update_steps=300),
    "llmcmc": dict(
        num_samples=50, learning_rate=1e-2, warmup_steps=300, update_steps=300,
        initial_warmup=100, initial_samples=200, update_warmup=20, update_samples=400,
    ),
}


class Built(NamedTuple):
    method: PosteriorMethod
    init: Callable
    update: Callable
    sample: Callable
    traces: list  # one entry per trace of ``update``


@functools.cache
def built(name: str) -> Built:
    overrides = dict(SHARED_OVERRIDES.get(name, {}))
    fields = {f.name for f in dataclasses.fields(METHODS[name][1])}
    overrides = {k: v for k, v in overrides.items() if k in fields}  # the EKF is edited elsewhere
    method = make_method(name, MODEL, beta=BETA, **overrides)
    traces: list = []

    def update(key, state, pair):
        traces.append(None)
        return method.update(key, state, pair)

    return Built(method, jax.jit(method.init, static_argnums=2), jax.jit(update), jax.jit(method.sample, static_argnums=2), traces)


# ----------------------------------------------------------------------------- training


def test_buffer_append_keeps_all_rows_and_saturates():
    warm = random_pairs(jax.random.key(0), 2)
    new = random_pairs(jax.random.key(1), 3)
    buf = make_buffer(warm, 4)
    assert int(buf.count) == 2 and buf.pairs.y.shape == (4,)
    np.testing.assert_array_equal(buf.pairs.w, [1, 1, 0, 0])
    for i in range(3):
        buf = jax.jit(append_pair)(buf, row(new, i))
    assert int(buf.count) == 4  # the third append is past capacity: dropped
    np.testing.assert_array_equal(buf.pairs.xa[:2], warm.xa)
    np.testing.assert_array_equal(buf.pairs.xa[2:], new.xa[:2])
    np.testing.assert_array_equal(buf.pairs.w, [1, 1, 1, 1])
    with pytest.raises(ValueError, match="capacity"):
        make_buffer(warm, 1)
    empty = make_buffer(jax.tree.map(lambda a: a[:0], warm), 3)
    assert int(empty.count) == 0 and float(jnp.sum(empty.pairs.w)) == 0.0


def test_minibatch_with_replacement_among_valid_rows():
    pairs = make_buffer(random_pairs(jax.random.key(0), 3), 10).pairs
    batch = sample_minibatch(jax.random.key(1), pairs, 64)
    np.testing.assert_array_equal(batch.w, np.ones(64))  # never a padding row
    # every drawn row is one of the three valid ones, and all three appear (with replacement)
    match = jnp.all(batch.xa[:, None] == pairs.xa[None, :3], axis=(2, 3))  # [64, 3]
    assert bool(jnp.all(jnp.sum(match, axis=1) == 1))
    assert bool(jnp.all(jnp.any(match, axis=0)))


# ----------------------------------------------------------------------------- Laplace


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
        precision = _ggn_precision(jac, hess, lam)
        draws = _laplace_samples(ks, theta_map, _precision_cholesky(precision), 40_000)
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
        jac, hess = _bt_curvature(logit_fn, w, padded)
        return w, jax.grad(neg_log_joint)(w), _ggn_precision(jac, hess, lam), jax.hessian(neg_log_joint)(w)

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
        jac, hess = _bt_curvature(lambda t, pr: pair_logits(MODEL, t, pr, beta), theta, pairs)
        return _ggn_precision(jac, hess, lam), expected

    ggn, expected = both(theta, pairs)
    np.testing.assert_allclose(ggn, expected, rtol=1e-4, atol=1e-2)
    # default low-rank factor: the same full P x P precision, exactly
    np.testing.assert_allclose(_lowrank_precision(state.factor), expected, rtol=1e-4, atol=1e-2)
    dense = make_method("laplace", MODEL, beta=BETA, curvature="dense", **{k: v for k, v in SHARED_OVERRIDES["laplace"].items() if k != "curvature"})
    dstate = dense.init(jax.random.key(6), random_pairs(jax.random.key(5), WARM_N), CAPACITY)
    dstate, _ = dense.update(jax.random.key(7), dstate, row(random_pairs(jax.random.key(8), 1), 0))
    np.testing.assert_allclose(dstate.params, theta, rtol=1e-6, atol=1e-6)  # same training
    np.testing.assert_allclose(dstate.factor.chol @ dstate.factor.chol.T, expected, rtol=1e-4, atol=1e-2)


def test_laplace_lowrank_factor_samples_the_inverse_precision():
    """Λ = Σ_i h_i J_iᵀJ_i + λI with n < P (one padding row h = 0): the factor rebuilds Λ and
    its draws have covariance Λ⁻¹ (dense inverse as the reference)."""
    n, p, lam = 6, 9, 2.5
    kj, kh, ks = jax.random.split(jax.random.key(11), 3)
    jac = jax.random.normal(kj, (n, 1, p))
    hess = jax.random.uniform(kh, (n, 1, 1), minval=0.1, maxval=2.0).at[-1].set(0.0)
    factor = _lowrank_factor(jac, hess, lam)
    exact = _ggn_precision(jac, hess, lam)
    np.testing.assert_allclose(_lowrank_precision(factor), exact, rtol=1e-5, atol=1e-5)
    mean = jnp.arange(p, dtype=jnp.float32)
    draws = _lowrank_samples(ks, mean, factor, 200_000)
    cov = jnp.linalg.inv(exact)
    np.testing.assert_allclose(draws.mean(0), mean, atol=5 * float(jnp.sqrt(jnp.max(jnp.diag(cov)))) / np.sqrt(200_000))
    np.testing.assert_allclose(jnp.cov(draws.T), cov, atol=0.02 * float(jnp.max(jnp.diag(cov))))


# ----------------------------------------------------------------------------- LLMCMC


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
    run = jax.jit(_run_nuts, static_argnums=(1, 3, 4))
    res = run(jax.random.key(8), logdensity, jnp.zeros(3), 300, 3000)
    assert res.samples.shape == (3000, 3)
    assert 0.6 < float(res.acceptance_rate) < 0.99 and int(res.num_divergent) == 0
    _assert_moments(res.samples, mean, cov)
    # the per-update path: resume from the last position, re-tune only the step size
    res2 = jax.jit(_run_nuts, static_argnums=(1, 3, 4))(
        jax.random.key(9), logdensity, res.position, 20, 3000, step_size=res.step_size, inverse_mass_matrix=res.inverse_mass_matrix
    )
    _assert_moments(res2.samples, mean, cov)
    np.testing.assert_array_equal(res2.inverse_mass_matrix, res.inverse_mass_matrix)


def test_last_layer_design_reproduces_pair_logits():
    theta = MODEL.init(jax.random.key(10))
    pairs = random_pairs(jax.random.key(11), 7)._replace(ma=jnp.ones((7, SEG_LEN)).at[:, -2:].set(0.0))
    start, stop = MODEL.last_layer_slice
    design = _last_layer_design(MODEL, theta, pairs, 3.0)
    assert design.shape == (7, stop - start)
    np.testing.assert_allclose(design @ theta[start:], pair_logits(MODEL, theta, pairs, 3.0), rtol=1e-5, atol=1e-5)
    logdensity = _last_layer_logdensity(design, pairs.y, pairs.w, 2.0)
    expected = -7 * bt_loss(MODEL, theta, pairs, 3.0) - 0.5 * jnp.sum(theta[start:] ** 2) / 4.0
    np.testing.assert_allclose(logdensity(theta[start:]), expected, rtol=1e-5)


# ----------------------------------------------------------------------------- ensemble / dropout


def test_ensemble_members_differ_and_get_independent_minibatch_streams():
    pairs = make_buffer(random_pairs(jax.random.key(15), 3), 6).pairs  # 3 pairs < batch 8
    opt = make_optimizer("adam", 1e-2)
    theta = MODEL.init(jax.random.key(16))
    same = jnp.stack([theta] * 4)  # identical starting points: only the minibatch streams differ

    def loss_fn(t, batch, key):
        return bt_loss(MODEL, t, batch)

    @jax.jit
    def train_both(keys):
        kw = dict(num_steps=20, batch_size=8, loss_fn=loss_fn, optimizer=opt)
        par, _ = _train_members(keys, same, jax.vmap(opt.init)(same), pairs, parallel=True, **kw)
        seq, _ = _train_members(keys, same, jax.vmap(opt.init)(same), pairs, parallel=False, **kw)
        return par, seq

    out, seq = train_both(jax.random.split(jax.random.key(17), 4))
    dists = [float(jnp.max(jnp.abs(out[i] - out[j]))) for i in range(4) for j in range(i + 1, 4)]
    assert min(dists) > 1e-4, dists
    np.testing.assert_allclose(seq, out, atol=1e-5)  # the sequential (memory-saving) mode agrees

    b = built("ensemble")
    state = b.init(jax.random.key(18), random_pairs(jax.random.key(19), WARM_N), CAPACITY)
    members = b.sample(jax.random.key(0), state, 3)
    assert members.shape == (3, MODEL.num_params)
    assert min(float(jnp.max(jnp.abs(members[i] - members[j]))) for i in range(3) for j in range(i + 1, 3)) > 1e-2
    with pytest.raises(ValueError, match="3 members"):
        b.sample(jax.random.key(0), state, 5)


def test_dropout_masks_drop_weights_only_and_differ():
    b = built("dropout")
    state = b.init(jax.random.key(20), random_pairs(jax.random.key(21), WARM_N), CAPACITY)
    thetas = b.sample(jax.random.key(22), state, 50)
    wmask = MODEL.weight_mask()
    theta = np.asarray(state.params)
    t = np.asarray(thetas)
    np.testing.assert_array_equal(t[:, ~wmask], np.broadcast_to(theta[~wmask], (50, int((~wmask).sum()))))
    kept = t[:, wmask] != 0
    np.testing.assert_allclose(t[:, wmask][kept], np.broadcast_to(theta[wmask], kept.shape)[kept] / 0.7, rtol=1e-6)
    assert abs(1 - kept.mean() - 0.3) < 0.03  # dropout rate
    assert len({tuple(m) for m in kept}) == 50  # every mask different
    # the training loss uses a fresh mask per key
    a = _dropout_params(jax.random.key(0), state.params, jnp.asarray(wmask), 0.3)
    b = _dropout_params(jax.random.key(1), state.params, jnp.asarray(wmask), 0.3)
    assert not np.array_equal(a, b)


# The "retrain on all data" test. Warm-up: a ≻ b twice; one update: b ≻ a on the same
# segments. Trained on all three labels the BT optimum is p(a ≻ b) = 2/3; trained on the
# newest label only p → 0, on the warm-up only p → 1.


@pytest.mark.parametrize("name", ["ensemble", "dropout", "laplace", "llmcmc"])
def test_update_retrains_on_all_data_so_far(name):
    b = built(name)
    base = random_pairs(jax.random.key(23), 1)
    warm = concat(base, base)._replace(y=jnp.ones(2))
    newest = row(base, 0)._replace(y=jnp.zeros(()))
    state = b.init(jax.random.key(24), warm, CAPACITY)
    state, info = b.update(jax.random.key(25), state, newest)

    assert int(state.buffer.count) == 3
    np.testing.assert_array_equal(state.buffer.pairs.y, [1, 1, 0, 0])
    np.testing.assert_array_equal(state.buffer.pairs.w, [1, 1, 1, 0])

    one = jax.tree.map(lambda a: a[None], newest)
    if name == "ensemble":
        probs = jax.vmap(lambda t: pair_probs(MODEL, t, one, BETA)[0])(state.params)  # every member
    elif name == "dropout":
        thetas = b.sample(jax.random.key(26), state, 200)
        probs = jnp.mean(jax.vmap(lambda t: pair_probs(MODEL, t, one, BETA)[0])(thetas))  # MC-dropout predictive
    else:
        probs = pair_probs(MODEL, state.params, one, BETA)[0]  # the MAP / trained network
    np.testing.assert_allclose(probs, 2 / 3, atol=0.12)
    np.testing.assert_allclose(info.loss, -(2 / 3 * np.log(2 / 3) + 1 / 3 * np.log(1 / 3)), atol=0.08)

    if name == "llmcmc":  # the chain's log-density also covers all three labels
        thetas = b.sample(jax.random.key(27), state, 50)
        pred = float(jnp.mean(jax.vmap(lambda t: pair_probs(MODEL, t, one, BETA)[0])(thetas)))
        assert 0.5 < pred < 0.9, pred
        # samples are the trained body with stored last-layer draws spliced in
        start, _ = MODEL.last_layer_slice
        np.testing.assert_array_equal(thetas[:, :start], jnp.broadcast_to(state.params[:start], (50, start)))
        assert len({tuple(np.asarray(t[start:])) for t in thetas}) == 50  # without replacement
        assert b.sample(jax.random.key(28), state, 60).shape == (60, MODEL.num_params)  # with replacement


@pytest.mark.parametrize("name", ["ensemble", "dropout", "laplace", "llmcmc"])
def test_no_warmup_mode(name):
    """τ = 0 (SPEC §1): init on zero pairs (no training, an empty buffer), then learn."""
    b = built(name)
    state = b.init(jax.random.key(40), jax.tree.map(lambda a: a[:0], random_pairs(jax.random.key(41), 1)), CAPACITY)
    assert int(state.buffer.count) == 0
    state, info = b.update(jax.random.key(42), state, row(random_pairs(jax.random.key(43), 1), 0))
    assert int(state.buffer.count) == 1 and bool(jnp.isfinite(info.loss))
    thetas = b.sample(jax.random.key(44), state, b.method.num_samples)
    assert bool(jnp.all(jnp.isfinite(thetas)))


# ----------------------------------------------------------------------------- registry / contract

def test_registry_names_and_overrides():
    assert {"ensemble", "dropout", "laplace", "llmcmc"} <= set(METHODS)
    method = make_method("laplace", MODEL, num_samples=5, update_steps=7)
    assert isinstance(method, PosteriorMethod) and method.name == "laplace" and method.num_samples == 5
    assert make_method("ensemble", MODEL, num_samples=5).num_samples == 5  # "same M" alias
    with pytest.raises(ValueError, match=r"'bogus'.*'dropout'"):
        make_method("dropout", MODEL, bogus=1)
    with pytest.raises(ValueError, match="unknown posterior method"):
        make_method("nope", MODEL)
    cfg = reduced_compute(EnsembleConfig(), 12)
    assert cfg.update_steps == 12 and cfg.warmup_steps == 420


@pytest.mark.parametrize("name", sorted(METHODS))
def test_contract(name):
    b = built(name)
    n = b.method.num_samples if name == "ensemble" else 7
    warm = random_pairs(jax.random.key(30), WARM_N)
    new = random_pairs(jax.random.key(31), CAPACITY - WARM_N)

    def run(k_init, k_sample):
        state = b.init(k_init, warm, CAPACITY)
        infos = []
        for i in range(CAPACITY - WARM_N):
            state, info = b.update(jax.random.fold_in(k_init, i), state, row(new, i))
            infos.append(info)
        return state, infos, b.sample(k_sample, state, n)

    state, infos, thetas = run(jax.random.key(1), jax.random.key(2))
    assert len(b.traces) == 1  # update traced once for every call with these shapes
    assert thetas.shape == (n, MODEL.num_params)
    assert bool(jnp.all(jnp.isfinite(thetas)))
    for info in infos:
        for leaf in jax.tree.leaves(info):
            assert jnp.ndim(leaf) == 0 and bool(jnp.isfinite(leaf))
    for leaf in jax.tree.leaves(state):
        if jnp.issubdtype(jnp.asarray(leaf).dtype, jnp.floating):
            assert bool(jnp.all(jnp.isfinite(leaf)))

    _, _, again = run(jax.random.key(1), jax.random.key(2))
    np.testing.assert_array_equal(again, thetas)  # same seed, same result
    _, _, other_init = run(jax.random.key(3), jax.random.key(2))
    assert not np.allclose(other_init, thetas)
    other_sample = b.sample(jax.random.key(4), state, n)
    if name == "ensemble":
        np.testing.assert_array_equal(other_sample, thetas)  # the members themselves
    else:
        assert not np.allclose(other_sample, thetas)
