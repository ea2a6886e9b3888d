"""Reward quality at the end of a run (``summary.json["reward_quality"]``) against
hand-computed values: NumPy / SciPy correlations, explicit segment sums, and EPIC's closed
forms (affine transform 0, negation 1); the separable fast path of the MuJoCo reward
against the generic canonicalisation."""

from __future__ import annotations

from types import SimpleNamespace

import jax
import numpy as np
import pytest
from scipy.stats import spearmanr

from prefekf.data.datasets import make_synthetic, synthetic_reward
from prefekf.data.datasets.mujoco_rewards import true_reward_fn
from prefekf.experiments.reward_quality import QUALITY_KEYS, run_reward_quality
from prefekf.data.pairs import QuerySet
from prefekf.maths.evaluation.reward_metrics import canonicalize


@pytest.fixture
def small():
    ds = make_synthetic(seed=1, num_trajectories=6, length=20)
    a = np.array([0, 25, 41, 60, 83])
    b = np.array([5, 47, 100, 64, 110])
    la = np.array([10, 10, 5, 10, 7]); lb = np.array([10, 8, 5, 10, 7])
    test = QuerySet(a, la, b, lb, a // 20, b // 20)
    return ds, SimpleNamespace(mode="segments", test=test)


def test_correlations_against_numpy_and_scipy(small):
    ds, task = small
    learned = lambda o: o[:, 0] ** 3 - o[:, 1]  # noqa: E731
    q = run_reward_quality(jax.random.key(0), learned, ds, task)
    t = task.test
    segs = list(zip(np.r_[t.a_start, t.b_start], np.r_[t.a_len, t.b_len]))
    covered = sorted({i for s, n in segs for i in range(s, s + n)})
    lr, tr = learned(ds.observations), ds.rewards.astype(np.float64)
    assert q["reward_pearson"] == pytest.approx(np.corrcoef(lr[covered], tr[covered])[0, 1], rel=1e-9)
    ret_l = [sum(lr[i] for i in range(s, s + n)) for s, n in segs]
    ret_t = [sum(tr[i] for i in range(s, s + n)) for s, n in segs]
    assert q["segment_return_pearson"] == pytest.approx(np.corrcoef(ret_l, ret_t)[0, 1], rel=1e-6)
    assert q["segment_return_spearman"] == pytest.approx(spearmanr(ret_l, ret_t).statistic, rel=1e-9)
    assert 0.0 < q["epic"] < 1.0


def test_epic_closed_forms_and_nulls(small):
    ds, task = small
    same = run_reward_quality(jax.random.key(0), lambda o: 3.0 * synthetic_reward(o) + 2.0, ds, task)
    assert same["epic"] == pytest.approx(0.0, abs=1e-6) and same["reward_pearson"] == pytest.approx(1.0)
    assert same["segment_return_pearson"] < 0.999  # segments of unequal length: the shift adds 2 L to a return
    scaled = run_reward_quality(jax.random.key(0), lambda o: 3.0 * synthetic_reward(o), ds, task)
    assert scaled["segment_return_pearson"] == pytest.approx(1.0) and scaled["segment_return_spearman"] == pytest.approx(1.0)
    neg = run_reward_quality(jax.random.key(0), lambda o: -synthetic_reward(o), ds, task)
    assert neg["epic"] == pytest.approx(1.0, abs=1e-6) and neg["reward_pearson"] == pytest.approx(-1.0)
    const = run_reward_quality(jax.random.key(0), lambda o: np.ones(o.shape[0]), ds, task)
    assert const["reward_pearson"] is None  # a constant reward has no correlation
    soar_like = SimpleNamespace(mode="success_failure", test=task.test)
    assert run_reward_quality(jax.random.key(0), lambda o: o[:, 0], ds, soar_like) == dict.fromkeys(QUALITY_KEYS)


@pytest.mark.parametrize("env_id", ["HalfCheetah-v5", "Hopper-v5"])
def test_separable_mujoco_reward_canonicalises_like_the_generic_estimator(env_id):
    rng = np.random.default_rng(0)
    n_state = 18 if env_id == "HalfCheetah-v5" else 12
    n_act = 6 if env_id == "HalfCheetah-v5" else 3
    s, s2 = rng.normal(size=(40, n_state)), rng.normal(size=(40, n_state))
    s[:, 1] = s2[:, 1] = 1.2  # Hopper: healthy height
    a = rng.normal(size=(40, n_act))
    S, A = rng.normal(size=(16, n_state)), rng.normal(size=(16, n_act))
    S[::2, 1] = 1.2
    fast = true_reward_fn(env_id)
    plain = lambda x, u, y: fast(x, u, y)  # noqa: E731  (unmarked: O(N M) path)
    np.testing.assert_allclose(canonicalize(fast, s, a, s2, S, A), canonicalize(plain, s, a, s2, S, A), rtol=1e-10, atol=1e-10)
