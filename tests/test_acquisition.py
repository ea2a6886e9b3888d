"""Acquisition scores and metrics against hand-computed values and exact integrals."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import integrate

from prefekf.maths.scoring.acquisition import (
    ACQUISITIONS,
    binary_entropy,
    disagreement,
    entropy,
    infogain,
    make_selector,
    select,
    select_power,
)
from prefekf.maths.evaluation.metrics import accuracy, brier, ece, evaluate, log_likelihood, reliability


def test_infogain_hand_computed():
    # Two models: P1 = 0.9, P2 = 0.1 → P̄ = 0.5; I = H(0.5) − mean H(P_m) = 1 − H(0.9)
    h09 = -(0.9 * math.log2(0.9) + 0.1 * math.log2(0.1))
    got = infogain(None, jnp.array([[0.9, 0.1], [0.5, 0.5], [1.0, 0.0], [1.0, 1.0]]))
    np.testing.assert_allclose(np.asarray(got), [1 - h09, 0.0, 1.0, 0.0], atol=1e-6)
    # literal formula of the paper's appendix "Acquisition functions": (1/M) Σ_y Σ_m P_m(y) log2(M P_m(y) / Σ_m' P_m'(y))
    p = np.array([0.2, 0.7, 0.4])
    lit = 0.0
    for py in (p, 1 - p):
        lit += np.sum(py * np.log2(len(p) * py / py.sum()))
    np.testing.assert_allclose(float(infogain(None, jnp.asarray(p)[None])[0]), lit / len(p), rtol=1e-5)


def test_infogain_no_nan_when_saturated():
    p = jnp.array([[0.0, 0.0, 1.0], [1e-30, 1.0, 1.0]])
    assert np.all(np.isfinite(np.asarray(infogain(None, p))))


def test_infogain_converges_to_exact_mutual_information():
    """Gaussian/logistic toy: θ ~ N(m, s²), p(y=1|θ) = σ(θ). Exact I(θ; y) by quadrature."""
    m, s = 0.4, 1.3
    sig = lambda t: 1 / (1 + np.exp(-t))
    dens = lambda t: np.exp(-0.5 * ((t - m) / s) ** 2) / (s * math.sqrt(2 * math.pi))
    pbar = integrate.quad(lambda t: dens(t) * sig(t), -30, 30)[0]
    hb = lambda q: -(q * np.log2(q) + (1 - q) * np.log2(1 - q))
    exact = hb(pbar) - integrate.quad(lambda t: dens(t) * hb(sig(t)), -30, 30)[0]
    theta = m + s * jax.random.normal(jax.random.key(0), (200_000,))
    est = float(infogain(None, jax.nn.sigmoid(theta)[None, :])[0])
    assert abs(est - exact) < 3e-3
    small = float(infogain(None, jax.nn.sigmoid(theta[:20])[None, :])[0])
    assert abs(small - exact) > abs(est - exact)  # more samples, closer


def test_disagreement_entropy_hand_computed():
    p = jnp.array([[0.9, 0.1], [0.3, 0.3]])
    np.testing.assert_allclose(np.asarray(disagreement(None, p)), [0.16, 0.0], atol=1e-6)
    h03 = -(0.3 * math.log2(0.3) + 0.7 * math.log2(0.7))
    np.testing.assert_allclose(np.asarray(entropy(None, p)), [1.0, h03], atol=1e-6)
    np.testing.assert_allclose(np.asarray(binary_entropy(jnp.array([0.0, 1.0]))), [0.0, 0.0])


def test_select_never_reasks_and_random_is_without_replacement():
    scores = jnp.array([0.1, 5.0, 3.0, jnp.nan])
    asked = jnp.array([False, True, False, False])
    idx, sc = select(scores, asked)
    assert int(idx) == 2 and float(sc) == 3.0
    # random querying over a pool of 50: 50 draws hit every query exactly once
    asked = jnp.zeros(50, bool)
    seen = []
    for k in jax.random.split(jax.random.key(0), 50):
        i, _ = select(ACQUISITIONS["random"](k, jnp.zeros((50, 1))), asked)
        seen.append(int(i))
        asked = asked.at[int(i)].set(True)
    assert sorted(seen) == list(range(50))
    i, _ = select(jnp.zeros(50), asked)
    assert int(i) == -1


@pytest.mark.parametrize("power", [1.0, 2.0])
def test_power_selection_draws_in_proportion_to_score_power(power):
    # scores 1, 2, 3 unasked, a zero, a NaN and an asked 4: P(i) = s_i^γ / Σ s^γ over {1, 2, 3}
    scores = jnp.array([1.0, 2.0, 3.0, 0.0, jnp.nan, 4.0])
    asked = jnp.array([False, False, False, False, False, True])
    n = 20_000
    idx, sc = jax.vmap(lambda k: select_power(k, scores, asked, power))(jax.random.split(jax.random.key(1), n))
    idx = np.asarray(idx)
    counts = np.bincount(idx, minlength=6) / n
    want = np.array([1.0, 2.0, 3.0]) ** power
    want = want / want.sum()
    np.testing.assert_allclose(counts[:3], want, atol=4 * np.sqrt(0.25 / n))
    assert counts[3:].sum() == 0.0  # zero, NaN and asked scores are never drawn
    np.testing.assert_array_equal(np.asarray(sc), np.asarray(scores)[idx])  # the drawn query's own score


def test_power_selection_edge_cases():
    key = jax.random.key(0)
    # no positive score left: uniform over the unasked
    scores, asked = jnp.zeros(4), jnp.array([True, False, False, True])
    idx = np.asarray(jax.vmap(lambda k: select_power(k, scores, asked)[0])(jax.random.split(key, 4000)))
    assert set(idx.tolist()) == {1, 2} and abs(np.mean(idx == 1) - 0.5) < 0.05
    # everything asked: -1, as with arg-max
    assert int(select_power(key, jnp.ones(3), jnp.ones(3, bool))[0]) == -1
    # a huge power is arg-max
    scores = jnp.array([0.5, 0.9, 0.89, 0.1])
    assert int(make_selector("power", 500.0)(key, scores, jnp.zeros(4, bool))[0]) == 1
    assert int(make_selector("argmax")(key, scores, jnp.zeros(4, bool))[0]) == 1
    with pytest.raises(ValueError, match="selection"):
        make_selector("softmax")
    with pytest.raises(ValueError, match="selection_power"):
        make_selector("power", 0.0)


def test_metrics_hand_computed():
    p = np.array([0.95, 0.85, 0.15, 0.5, 0.62])
    y = np.array([1.0, 0.0, 0.0, 1.0, 1.0])
    ll = np.mean(np.log([0.95, 0.15, 0.85, 0.5, 0.62]))
    assert log_likelihood(p, y) == pytest.approx(ll)
    assert accuracy(p, y) == pytest.approx((1 + 0 + 1 + 0.5 + 1) / 5)
    assert brier(p, y) == pytest.approx(np.mean((p - y) ** 2))
    # ECE by hand: bins [0.9,1]: {0.95 → y 1}, [0.8,0.9): {0.85 → 0}, [0.1,0.2): {0.15 → 0},
    # [0.5,0.6): {0.5 → 1}, [0.6,0.7): {0.62 → 1}
    by_hand = (abs(1 - 0.95) + abs(0 - 0.85) + abs(0 - 0.15) + abs(1 - 0.5) + abs(1 - 0.62)) / 5
    assert ece(p, y) == pytest.approx(by_hand)
    r = reliability(p, y)
    assert r["count"] == [0, 1, 0, 0, 0, 1, 1, 0, 1, 1]
    # two in one bin
    assert ece(np.array([0.31, 0.39]), np.array([1.0, 0.0])) == pytest.approx(abs(0.5 - 0.35))
    assert ece(np.array([1.0, 0.0]), np.array([1.0, 0.0])) == 0.0  # 1.0 lands in the last bin


def test_loglik_clipping_is_for_the_log_only():
    p, y = np.array([0.0, 1.0]), np.array([1.0, 1.0])
    assert log_likelihood(p, y) == pytest.approx(0.5 * (math.log(1e-6) + math.log(1 - 1e-6)))
    assert brier(p, y) == 0.5
    m = evaluate(np.array([0.5, 0.5]), np.array([0.0, 1.0]))
    assert m["test_loglik"] == pytest.approx(math.log(0.5))


def test_metrics_reject_bad_shapes():
    with pytest.raises(ValueError, match="equal-length"):
        log_likelihood(np.zeros(3), np.zeros(2))


def _epig_double_sum(probs, targets, weights):
    """EPIG in bits by brute force in float64: for each pair and target, the 2 × 2 joint
    p(y, y*) = Σ_m w_m p_m(y) p_m(y*) and the mutual information Σ p log(p / (p(y) p(y*)))."""
    out = np.zeros(len(probs))
    for n, row in enumerate(probs):
        total = 0.0
        for t in targets:
            mi = 0.0
            for y in (0, 1):
                py = row if y else 1 - row
                for ys in (0, 1):
                    pt = t if ys else 1 - t
                    joint = float(np.sum(weights * py * pt))
                    marg = float(np.sum(weights * py)) * float(np.sum(weights * pt))
                    if joint > 0:
                        mi += joint * math.log(joint / marg)
            total += mi
        out[n] = total / len(targets) / math.log(2)
    return out


@pytest.mark.parametrize("weighted", [False, True])
def test_epig_matches_a_float64_double_sum(weighted):
    from prefekf.maths.scoring.acquisition import epig

    rng = np.random.default_rng(3)
    n, m, k = 37, 9, 11
    probs = rng.uniform(0.02, 0.98, (n, m))
    probs[0] = 0.5                    # models agree: no information about anything
    probs[1, :] = [1.0] * 4 + [0.0] * 5  # saturated disagreement: finite, exact zeros inside
    w = rng.dirichlet(np.ones(m)) if weighted else np.full(m, 1.0 / m)
    key = jax.random.key(5)
    with jax.enable_x64(True):
        got = np.asarray(epig(key, jnp.asarray(probs), jnp.asarray(w) if weighted else None, num_targets=k, target_rows=20,
                              block_rows=8))
        idx = np.asarray(jax.random.randint(jax.random.fold_in(key, 2), (k,), 0, 20))
    assert idx.max() < 20  # targets only from the first target_rows rows (the pool)
    np.testing.assert_allclose(got, _epig_double_sum(probs, probs[idx], w), rtol=1e-9, atol=1e-12)
    assert got[0] == pytest.approx(0.0, abs=1e-12) and np.all(got >= 0.0)
    # float32 with the default block size agrees to rounding; rows beyond target_rows never matter
    other = probs.copy()
    other[20:] = rng.uniform(0.02, 0.98, (n - 20, m))
    f32 = np.asarray(epig(key, jnp.asarray(other, jnp.float32), None if not weighted else jnp.asarray(w, jnp.float32),
                          num_targets=k, target_rows=20))
    idx32 = np.asarray(jax.random.randint(jax.random.fold_in(key, 2), (k,), 0, 20))  # 32-bit draws differ from x64's
    ref = _epig_double_sum(other, other[idx32], w)
    np.testing.assert_allclose(f32[:20], ref[:20], atol=2e-5)


def test_epig_is_bounded_by_infogain():
    """I(y; y*) ≤ I(y; θ) for every target (data processing: y* depends on x only through
    θ), so EPIG ≤ InfoGain row by row."""
    from prefekf.maths.scoring.acquisition import epig

    probs = jax.random.uniform(jax.random.key(0), (500, 30), minval=0.01, maxval=0.99)
    e = np.asarray(epig(jax.random.key(1), probs, num_targets=64))
    assert np.all(e <= np.asarray(infogain(None, probs)) + 1e-5) and e.max() > 1e-3


@pytest.mark.parametrize("weighted", [False, True])
def test_epig_quadratic_matches_its_double_sum_and_the_exact_information(weighted):
    """The quadratic estimator is Σ_k C_k² / (2 v v_k) / K over every target row (a float64
    double sum checks the matrix form), and for weakly dependent labels it approaches the
    exact mutual information averaged over the same targets."""
    from prefekf.maths.scoring.acquisition import epig_quadratic

    rng = np.random.default_rng(11)
    n, m, k = 25, 7, 15
    w = rng.dirichlet(np.ones(m)) if weighted else np.full(m, 1.0 / m)
    base = rng.uniform(0.2, 0.8, (n, 1))
    for spread, tol in ((0.15, None), (0.01, 0.02)):
        probs = np.clip(base + spread * rng.normal(size=(n, m)), 0.01, 0.99)
        with jax.enable_x64(True):
            got = np.asarray(epig_quadratic(None, jnp.asarray(probs), jnp.asarray(w) if weighted else None, target_rows=k))
        pbar = probs @ w
        ref = np.zeros(n)
        for i in range(n):
            for j in range(k):
                c = np.sum(w * (probs[i] - pbar[i]) * (probs[j] - pbar[j]))
                ref[i] += c * c / (2 * pbar[i] * (1 - pbar[i]) * pbar[j] * (1 - pbar[j]))
        ref /= k * math.log(2)
        np.testing.assert_allclose(got, ref, rtol=1e-9, atol=1e-15)
        if tol is not None:  # weak dependence: the expansion is the exact information to second order
            exact = _epig_double_sum(probs, probs[:k], w)
            np.testing.assert_allclose(got, exact, rtol=tol)


def test_epig_stays_finite_when_rounding_pushes_the_mean_past_one():
    """Saturated models with weights summing to 1 + ε give p̄ = 1 + ε; an unclipped target
    entropy would be NaN and make every row's EPIG NaN (nothing could be chosen)."""
    from prefekf.acquisition import epig, epig_quadratic

    probs = jnp.concatenate([jnp.ones((5, 4), jnp.float32), jax.random.uniform(jax.random.key(0), (20, 4))], axis=0)
    w = jnp.asarray([0.25, 0.25, 0.25, 0.25 + 3e-7], jnp.float32)
    assert float((probs @ w)[0]) > 1.0  # the rounding this guards against
    for fn in (lambda: epig(jax.random.key(1), probs, w, num_targets=25), lambda: epig_quadratic(None, probs, w)):
        s = np.asarray(fn())
        assert np.all(np.isfinite(s)) and np.all(s >= 0)
