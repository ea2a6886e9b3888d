"""Rollouts in HalfCheetah-v5, normalised scores, reference scores of a (tiny) generated
dataset, and the closed-form MuJoCo rewards against the simulator."""

from __future__ import annotations

import hashlib
import importlib
import json

import gymnasium as gym
import h5py
import jax
import numpy as np
import pytest

from prefekf.data.datasets import write_d4rl_hdf5
from prefekf.data.datasets.mujoco_generated import generate_mujoco
from prefekf.offline_rl import (
    episode_seeds,
    epic_to_true_reward,
    evaluate_policy,
    load_sim_transitions,
    normalized_score,
    obs_from_state,
    reference_scores,
    sidecar_path,
    sim_state,
    true_reward_fn,
)
from prefekf.offline_rl.rollouts import mujoco_warnings_to_log

refmod = importlib.import_module("prefekf.offline_rl.reference_scores")  # the package re-exports a function of that name


def _make(env_id, steps):
    with mujoco_warnings_to_log():  # no MUJOCO_LOG.TXT in the working folder
        return gym.make(env_id, max_episode_steps=steps, disable_env_checker=True)


def _manual_return(env_id, seed, actions_fn, steps):
    env = _make(env_id, steps)
    env.reset(seed=int(seed))
    total = 0.0
    for t in range(steps):
        _, r, term, trunc, _ = env.step(actions_fn(t))
        total += r
        if term or trunc:
            break
    env.close()
    return total


def test_halfcheetah_rollout_shapes_determinism_and_one_call_per_step():
    calls = []

    def policy(obs):
        calls.append(obs.shape)
        return np.full((obs.shape[0], 6), 0.3, dtype=np.float32)

    res = evaluate_policy("HalfCheetah-v5", policy, 3, seed=7, max_episode_steps=30)
    assert res.returns.shape == (3,) and res.lengths.tolist() == [30, 30, 30]
    assert calls == [(3, 17)] * 30
    again = evaluate_policy("HalfCheetah-v5", policy, 3, seed=7, max_episode_steps=30)
    np.testing.assert_array_equal(res.returns, again.returns)
    other = evaluate_policy("HalfCheetah-v5", policy, 3, seed=8, max_episode_steps=30)
    assert not np.array_equal(res.returns, other.returns)
    ref = _manual_return("HalfCheetah-v5", episode_seeds(7, 3)[1], lambda t: np.full(6, 0.3, np.float32), 30)
    assert res.returns[1] == pytest.approx(ref, rel=1e-9)


def test_normalized_score_by_hand():
    np.testing.assert_allclose(normalized_score(np.array([0.0, 50.0, 100.0]), 0.0, 200.0), [0.0, 25.0, 50.0])
    assert normalized_score(np.array([-10.0]), -10.0, 10.0)[0] == 0.0
    assert normalized_score(1.0, None, 5.0) is None
    with pytest.raises(ValueError, match="equal"):
        normalized_score(1.0, 3.0, 3.0)


def _sha(path):
    return hashlib.sha256(path.read_bytes()).hexdigest()


@pytest.fixture(scope="module")
def tiny_generated(tmp_path_factory):
    """A tiny halfcheetah-mixed file (1 CEM iteration, 40-step episodes, 120 steps)."""
    opts = dict(search_iters=1, search_pop=2, search_horizon=10, max_episode_steps=40)
    return generate_mujoco("halfcheetah-mixed", num_states=120, cache_dir=tmp_path_factory.mktemp("cache"), **opts)


def test_reference_scores_generated_cached_attrs_and_none(tiny_generated, tmp_path, monkeypatch):
    path = tiny_generated
    before = _sha(path)
    refs = reference_scores(path, num_episodes=2, seed=3)
    assert refs is not None and refs.source == str(sidecar_path(path))
    assert _sha(path) == before  # the dataset file is never modified
    side = json.loads(sidecar_path(path).read_text())
    assert side["ref_min_score"] == pytest.approx(np.mean(side["random_returns"]))
    # R_random: uniform random actions from default_rng(seed), episode resets from episode_seeds
    rng = np.random.default_rng(3)
    manual = [_manual_return("HalfCheetah-v5", s, lambda t: rng.uniform(-1.0, 1.0, 6).astype(np.float32), 40) for s in episode_seeds(3, 2)]
    assert refs.r_random == pytest.approx(np.mean(manual), rel=1e-9)

    def boom(*a, **k):
        raise AssertionError("recomputed although cached")

    monkeypatch.setattr(refmod, "compute_reference_returns", boom)
    assert reference_scores(path, num_episodes=2, seed=3) == refs
    assert reference_scores(path, num_episodes=3, seed=3, compute=False) is None  # other settings: not cached

    obs = np.zeros((4, 2), np.float32)
    user = write_d4rl_hdf5(tmp_path / "user.hdf5", obs, np.zeros((4, 1)), np.zeros(4), np.zeros(4), np.ones(4))
    assert reference_scores(user) is None
    with h5py.File(user, "a") as f:
        f.attrs["ref_min_score"], f.attrs["ref_max_score"] = -5.0, 20.0
    assert reference_scores(user) == (-5.0, 20.0, "attrs")


@pytest.mark.parametrize("env_id", ["Hopper-v5", "Walker2d-v5", "HalfCheetah-v5"])
def test_true_reward_and_observation_match_the_simulator(env_id):
    """Random actions until the episode ends (the fall's terminal step has no healthy bonus)."""
    env = _make(env_id, 60)
    obs, _ = env.reset(seed=0)
    rng = np.random.default_rng(0)
    data = env.unwrapped.data
    s, a, s2, r, o = [], [], [], [], []
    for _ in range(60):
        s.append(sim_state(data.qpos[None], data.qvel[None])[0])
        o.append(obs)
        act = rng.uniform(-1, 1, env.action_space.shape).astype(np.float32)
        obs, rew, term, trunc, _ = env.step(act)
        a.append(act), r.append(rew), s2.append(sim_state(data.qpos[None], data.qvel[None])[0])
        if term or trunc:
            break
    env.close()
    fn = true_reward_fn(env_id)
    np.testing.assert_allclose(fn(np.array(s), np.array(a), np.array(s2)), r, atol=1e-6)
    np.testing.assert_allclose(obs_from_state(env_id, np.array(s)), np.array(o), atol=1e-6)
    if env_id != "HalfCheetah-v5":
        assert term, "random actions should make it fall within 60 steps"


def test_sim_transitions_and_epic_to_true_reward(tiny_generated, tmp_path):
    sim = load_sim_transitions(tiny_generated)
    assert sim.rows.size == 120 - 3  # three 40-step episodes; each last step has no stored successor
    # the closed-form reward on stored successive states reproduces the stored rewards
    with h5py.File(tiny_generated) as f:
        stored = f["rewards"][()][sim.rows]
    np.testing.assert_allclose(true_reward_fn("HalfCheetah-v5")(sim.states, sim.actions, sim.next_states), stored, atol=1e-5)
    key = jax.random.key(0)
    # obs[8] is the x velocity, positively related to the true reward (forward velocity − control
    # cost); with the same samples, negation maps ρ to −ρ, so D(R, f)² + D(R, −f)² = 1 exactly
    near = epic_to_true_reward(key, lambda o: o[:, 8], tiny_generated, num_samples=64)
    far = epic_to_true_reward(key, lambda o: -o[:, 8], tiny_generated, num_samples=64)
    assert 0.0 < near < far < 1.0
    assert near**2 + far**2 == pytest.approx(1.0, abs=1e-9)
    obs = np.zeros((4, 2), np.float32)
    user = write_d4rl_hdf5(tmp_path / "u.hdf5", obs, np.zeros((4, 1)), np.zeros(4), np.zeros(4), np.ones(4))
    assert epic_to_true_reward(key, lambda o: o[:, 0], user) is None
