"""EPIC on closed forms; Pearson / Spearman against SciPy; segment returns by hand."""

from __future__ import annotations

import jax
import numpy as np
import pytest
from scipy import stats

from prefekf.offline_rl import (
    canonicalize,
    epic_distance,
    pearson,
    pearson_distance,
    reward_quality,
    sample_marginals,
    segment_returns,
    spearman,
    state_reward,
)

GAMMA = 0.95
_rng = np.random.default_rng(0)
_W1, _W2, _W3 = _rng.normal(size=(3, 4)), _rng.normal(size=2), _rng.normal(size=3)


def reward(s, a, s2):
    """A nonlinear reward of (s, a, s')."""
    return np.tanh(s @ _W1).sum(-1) + np.sin(a @ _W2) * s[:, 0] + (s2 @ _W3) ** 2 / 3


def potential(s):
    return np.cos(s[:, 0] * 2.0) + s[:, 1] * s[:, 2]


def shaped(s, a, s2):
    return reward(s, a, s2) + GAMMA * potential(s2) - potential(s)


def other(s, a, s2):
    return np.sin(3 * s[:, 1]) - a[:, 1] ** 3 + s2[:, 2]


@pytest.fixture(scope="module")
def data():
    rng = np.random.default_rng(1)
    obs = rng.normal(size=(400, 3))
    acts = rng.uniform(-1, 1, size=(400, 2))
    nxt = obs + 0.3 * rng.normal(size=(400, 3))
    S, A = sample_marginals(jax.random.key(0), np.concatenate([obs, nxt]), acts, 64)
    return obs, acts, nxt, S, A


def _epic(ra, rb, d):
    obs, acts, nxt, S, A = d
    return epic_distance(ra, rb, obs, acts, nxt, S, A, gamma=GAMMA, max_rows=5000)


def test_potential_shaping_and_rescaling_have_distance_zero(data):
    assert _epic(reward, shaped, data) < 1e-6
    assert _epic(reward, lambda s, a, s2: 4.2 * reward(s, a, s2) + 7.0, data) < 1e-6
    assert _epic(shaped, lambda s, a, s2: 0.1 * shaped(s, a, s2), data) < 1e-6


def test_negation_has_distance_one_and_an_unrelated_reward_lies_between(data):
    assert _epic(reward, lambda s, a, s2: -reward(s, a, s2), data) == pytest.approx(1.0, abs=1e-6)
    d = _epic(reward, other, data)
    assert 0.3 < d < 0.95


def test_canonical_form_closed_forms(data):
    obs, acts, nxt, S, A = data
    # a pure potential-shaping reward canonicalises to a constant
    c = canonicalize(lambda s, a, s2: GAMMA * potential(s2) - potential(s), obs, acts, nxt, S, A, gamma=GAMMA)
    assert np.std(c) < 1e-9
    # R = f(s'): m(x) = mean_j f(S'_j) for every x, so C(R) = f(s') − mean_j f(S'_j)
    f = lambda s2: np.sin(s2[:, 0]) + s2[:, 1]  # noqa: E731
    c = canonicalize(lambda s, a, s2: f(s2), obs, acts, nxt, S, A, gamma=GAMMA)
    np.testing.assert_allclose(c, f(nxt) - f(S).mean(), atol=1e-12)
    with pytest.raises(ValueError, match="same M"):
        canonicalize(reward, obs, acts, nxt, S, A[:10], gamma=GAMMA)


def test_sample_marginals_shapes_and_membership(data):
    obs, acts, _, _, _ = data
    S, A = sample_marginals(jax.random.key(5), obs, acts, 50)
    assert S.shape == (50, 3) and A.shape == (50, 2)
    assert all(any(np.array_equal(s, o) for o in obs) for s in S[:5])


def test_pearson_spearman_match_scipy_with_ties():
    rng = np.random.default_rng(2)
    x = rng.integers(0, 5, 60).astype(float)  # many ties
    y = x + rng.normal(size=60)
    assert pearson(x, y) == pytest.approx(stats.pearsonr(x, y)[0], abs=1e-12)
    assert spearman(x, y) == pytest.approx(stats.spearmanr(x, y)[0], abs=1e-12)
    assert np.isnan(pearson(np.ones(5), np.arange(5.0)))
    assert pearson_distance(x, -x) == pytest.approx(1.0) and pearson_distance(x, 2 * x) == pytest.approx(0.0)


def test_segment_returns_and_reward_quality_by_hand():
    r = np.arange(10.0)
    np.testing.assert_array_equal(segment_returns(r, [0, 3, 7], 3), [3.0, 12.0, 24.0])
    np.testing.assert_array_equal(segment_returns(r, [0, 5], [2, 5]), [1.0, 35.0])
    with pytest.raises(ValueError, match="outside"):
        segment_returns(r, [8], 3)
    q = reward_quality(2 * r + 1, r, np.array([0, 2, 4, 6]), 4)
    assert q == pytest.approx({"reward_pearson": 1.0, "segment_return_pearson": 1.0, "segment_return_spearman": 1.0})
    q = reward_quality(-r, r, np.array([0, 2, 4, 6]), 4)
    assert q["segment_return_spearman"] == pytest.approx(-1.0)


def test_state_reward_shortcut_equals_the_sampled_canonical_form(data):
    obs, acts, nxt, S, A = data
    f = lambda x: np.tanh(x @ _W1).sum(-1)  # noqa: E731
    general = canonicalize(lambda s, a, s2: f(s), obs, acts, nxt, S, A, gamma=GAMMA)
    fast = canonicalize(state_reward(f), obs, acts, nxt, S, A, gamma=GAMMA)
    np.testing.assert_allclose(fast, general, atol=1e-12)
    np.testing.assert_allclose(fast, GAMMA * (f(nxt) - f(S).mean()), atol=1e-12)  # C(f(s)) = γ (f(s') − E f(S))
