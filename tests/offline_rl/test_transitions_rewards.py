"""Transitions loader (D4RL semantics) and the reward transform, on hand-built files."""

from __future__ import annotations

import h5py
import numpy as np
import pytest

from prefekf.data.datasets import DatasetError, write_d4rl_hdf5
from prefekf.offline_rl import (
    apply_reward_transform,
    fit_reward_transform,
    load_transitions,
    read_file_attrs,
    transform_rewards,
)

# three episodes: steps 0-2 end in a terminal, 3-4 in a timeout, 5-6 unfinished
_TERM = np.array([0, 0, 1, 0, 0, 0, 0], dtype=bool)
_TOUT = np.array([0, 0, 0, 0, 1, 0, 0], dtype=bool)


def _arrays(T: int = 7):
    obs = np.arange(T * 2, dtype=np.float32).reshape(T, 2)
    acts = -np.arange(T, dtype=np.float32)[:, None] * np.ones((1, 3), np.float32)
    rew = np.arange(T, dtype=np.float32) / 10
    return obs, acts, rew


def test_with_next_observations_keeps_every_step(tmp_path):
    obs, acts, rew = _arrays()
    nxt = obs + 100
    p = write_d4rl_hdf5(tmp_path / "d.hdf5", obs, acts, rew, _TERM, _TOUT, next_observations=nxt, metadata={"env_id": "X-v0"})
    tr = load_transitions(p)
    assert tr.size == 7 and tr.obs_dim == 2 and tr.act_dim == 3
    np.testing.assert_array_equal(tr.next_obs, nxt)
    np.testing.assert_array_equal(tr.dones, _TERM.astype(np.float32))  # timeouts do not stop bootstrapping
    np.testing.assert_array_equal(tr.timeouts, _TOUT)
    np.testing.assert_array_equal(tr.episodes, [0, 0, 0, 1, 1, 2, 2])
    np.testing.assert_array_equal(tr.actions, acts)
    assert read_file_attrs(p)["env_id"] == "X-v0"


def test_without_next_observations_derives_successors_within_episodes(tmp_path):
    obs, acts, rew = _arrays()
    p = write_d4rl_hdf5(tmp_path / "d.hdf5", obs, acts, rew, _TERM, _TOUT)
    tr = load_transitions(p)
    # the timeout step 4 and the unfinished step 6 have no successor: dropped;
    # the terminal step 2 is kept (done = 1, its s' is never used)
    kept = [0, 1, 2, 3, 5]
    np.testing.assert_array_equal(tr.obs, obs[kept])
    np.testing.assert_array_equal(tr.rewards, rew[kept])
    np.testing.assert_array_equal(tr.next_obs[[0, 1, 3, 4]], obs[[1, 2, 4, 6]])
    np.testing.assert_array_equal(tr.dones, [0, 0, 1, 0, 0])
    np.testing.assert_array_equal(tr.episodes, [0, 0, 0, 1, 2])


def test_missing_actions_names_file_and_field(tmp_path):
    p = tmp_path / "noact.hdf5"
    obs, _, rew = _arrays()
    with h5py.File(p, "w") as f:
        f["observations"], f["rewards"], f["terminals"] = obs, rew, _TERM
    with pytest.raises(DatasetError, match=r"noact\.hdf5.*'actions'"):
        load_transitions(p)
    with pytest.raises(DatasetError, match="no such file"):
        load_transitions(tmp_path / "missing.hdf5")


def test_zscore_hand_computed_and_clipped():
    z, t = transform_rewards(np.array([1.0, 2.0, 3.0, 4.0]))
    assert (t.mean, t.std) == pytest.approx((2.5, np.sqrt(1.25)))
    np.testing.assert_allclose(z, np.array([-1.5, -0.5, 0.5, 1.5]) / np.sqrt(1.25), rtol=1e-6)
    r = np.zeros(200)
    r[0] = 1000.0  # z of a single outlier among n is sqrt(n - 1) = 14.1
    z, _ = transform_rewards(r)
    assert z[0] == pytest.approx(10.0) and z.dtype == np.float32
    assert z[1] == pytest.approx(-1000.0 / 200 / (np.std(r)), rel=1e-5)


def test_transform_is_a_canonical_form_of_positive_affine_rewards():
    r = np.random.default_rng(0).normal(size=500)
    np.testing.assert_allclose(transform_rewards(3.7 * r - 12.0)[0], transform_rewards(r)[0], atol=1e-5)
    np.testing.assert_allclose(transform_rewards(-r)[0], -transform_rewards(r)[0], atol=1e-6)
    # fitted on one set, applied to another (e.g. dataset statistics for new states)
    t = fit_reward_transform(r)
    np.testing.assert_allclose(apply_reward_transform(t, np.array([t.mean])), [0.0], atol=1e-7)


def test_zero_and_constant_rewards_stay_zero():
    assert not np.any(transform_rewards(np.zeros(10))[0])
    z, t = transform_rewards(np.full(10, 5.0))
    assert not np.any(z) and t.std == 0.0
    with pytest.raises(ValueError, match="non-finite"):
        transform_rewards(np.array([0.0, np.nan]))


def test_floor_hand_computed():
    """The floor (absorbing-state reward after terminals) is the smallest transformed reward."""
    _, t = transform_rewards(np.array([1.0, 2.0, 3.0, 4.0]))
    assert t.floor == pytest.approx(-1.5 / np.sqrt(1.25))
    r = np.zeros(200)
    r[0] = -1000.0  # clipped at −10 first
    assert transform_rewards(r)[1].floor == pytest.approx(-10.0)
    assert transform_rewards(np.zeros(5))[1].floor == 0.0
