"""IQL: its pieces against hand-computed values, the whole update against closed forms
on a one-step bandit, and near-optimal control on a point-mass task."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

from prefekf.offline_rl import iql, transform_rewards, transitions_from_arrays
from prefekf.offline_rl.iql import IQLConfig

_train = jax.jit(iql.train, static_argnames=("num_steps", "config"))


def test_expectile_loss_hand_computed():
    diff = jnp.array([1.0, -2.0, 0.5])
    # weights 0.7, 0.3, 0.7 on squares 1, 4, 0.25
    assert float(iql._expectile_loss(diff, 0.7)) == pytest.approx((0.7 + 1.2 + 0.175) / 3, rel=1e-6)
    # expectile 0.5 is half the mean squared error
    assert float(iql._expectile_loss(diff, 0.5)) == pytest.approx(0.5 * (1 + 4 + 0.25) / 3, rel=1e-6)


def test_awr_weights_hand_computed_and_clipped():
    w = iql._awr_weights(jnp.array([0.0, 1.0, 2.0, -1.0]), 3.0, 100.0)
    np.testing.assert_allclose(np.asarray(w), [1.0, math.exp(3.0), 100.0, math.exp(-3.0)], rtol=1e-6)
    g = jax.grad(lambda a: jnp.sum(iql._awr_weights(a, 3.0, 100.0)))(jnp.array([0.1]))
    assert float(g[0]) == 0.0  # weights are constants for the actor loss


def test_soft_update_hand_computed():
    target = {"w": jnp.array([1.0, 2.0]), "b": (jnp.array(0.0),)}
    online = {"w": jnp.array([3.0, 2.0]), "b": (jnp.array(4.0),)}
    out = iql._soft_update(target, online, 0.25)
    np.testing.assert_allclose(np.asarray(out["w"]), [1.5, 2.0])
    assert float(out["b"][0]) == pytest.approx(1.0)


def test_td_target_hand_computed_with_absorbing_state():
    r, d, v_next = jnp.array([1.0, 2.0]), jnp.array([0.0, 1.0]), jnp.array([10.0, 10.0])
    np.testing.assert_allclose(np.asarray(iql._td_target(r, d, v_next, 0.9, 0.0)), [10.0, 2.0])
    # absorbing reward −1 forever after the terminal: 2 + 0.9 · (−1 / 0.1)
    np.testing.assert_allclose(np.asarray(iql._td_target(r, d, v_next, 0.9, -1.0)), [10.0, -7.0], rtol=1e-6)


def test_gaussian_log_prob_matches_scipy():
    mean, log_std, x = np.array([[0.2, -0.5]]), np.array([-1.0, 0.3]), np.array([[0.1, 0.4]])
    ref = stats.norm.logpdf(x, mean, np.exp(log_std)).sum()
    assert float(iql._gaussian_log_prob(jnp.asarray(mean), jnp.asarray(log_std), jnp.asarray(x))[0]) == pytest.approx(ref, rel=1e-5)


def test_config_validation():
    with pytest.raises(ValueError, match="lr_decay"):
        IQLConfig(lr_decay="critic")
    with pytest.raises(ValueError, match="expectile"):
        IQLConfig(expectile=1.0)
    c = IQLConfig()
    assert (c.learning_rate, c.batch_size, c.discount, c.target_update) == (3e-4, 256, 0.99, 0.005)
    assert (c.expectile, c.temperature, c.exp_adv_clip, c.hidden, c.num_steps) == (0.7, 3.0, 100.0, (256, 256), 1_000_000)


def _bandit_data(n: int = 4000) -> iql.IQLData:
    """Every transition terminal, reward = action, actions U(−1, 1), states irrelevant."""
    rng = np.random.default_rng(0)
    obs = rng.uniform(-1, 1, (n, 1)).astype(np.float32)
    a = rng.uniform(-1, 1, (n, 1)).astype(np.float32)
    return iql.IQLData(jnp.asarray(obs), jnp.asarray(a), jnp.asarray(a[:, 0]), jnp.asarray(obs), jnp.ones(n))


def test_update_closed_forms_on_terminal_bandit():
    """With r = a, done = 1, a ~ U(−1, 1): Q(s, a) = a (no bootstrapping), V = the
    τ-expectile of U(−1, 1), v = (√τ − √(1−τ)) / (√τ + √(1−τ)), and the AWR policy is the
    exponentially tilted uniform, whose mean is coth β − 1/β."""
    cfg = IQLConfig(hidden=(32, 32), num_steps=2000, learning_rate=1e-3)
    state = iql.init(jax.random.key(0), 1, 1, cfg)
    state, info = _train(jax.random.key(1), state, _bandit_data(), 2000, cfg)
    assert info.value_loss.shape == (2000,) and int(state.step) == 2000
    xs = jnp.linspace(-0.9, 0.9, 7)[:, None]
    xn = iql._normalise(xs, state.obs_mean, state.obs_std)
    tau, beta = cfg.expectile, cfg.temperature
    v_ref = (math.sqrt(tau) - math.sqrt(1 - tau)) / (math.sqrt(tau) + math.sqrt(1 - tau))  # 0.2087
    np.testing.assert_allclose(np.asarray(iql._mlp(state.value, xn)[:, 0]), v_ref, atol=0.04)
    np.testing.assert_allclose(np.asarray(iql._twin_q(state.critic, xn, xs)), np.broadcast_to(xs[:, 0], (2, 7)), atol=0.05)
    mean_ref = 1 / math.tanh(beta) - 1 / beta  # 0.6716
    np.testing.assert_allclose(np.asarray(iql.act(iql.policy_of(state), xs)[:, 0]), mean_ref, atol=0.04)


@pytest.mark.parametrize("decay, decayed", [("all", (True, True, True)), ("actor", (True, False, False)), ("none", (False,) * 3)])
def test_cosine_decay_reaches_zero_for_the_chosen_optimisers(decay, decayed):
    """(actor, critic, value) optimisers: after ``num_steps`` updates a decayed one stops moving."""
    cfg = IQLConfig(num_steps=4, lr_decay=decay)
    p, g = jnp.ones(3), jnp.full(3, 0.5)
    for tx, d in zip(iql._optimizers(cfg), decayed):
        opt = tx.init(p)
        first, opt = tx.update(g, opt, p)
        assert float(jnp.abs(first).max()) == pytest.approx(3e-4, rel=1e-3)  # Adam's first step is lr · sign(g)
        for _ in range(cfg.num_steps - 1):
            _, opt = tx.update(g, opt, p)
        last, _ = tx.update(g, opt, p)
        assert (float(jnp.abs(last).max()) == 0.0) == d


# ----------------------------------------------------------------- point mass

_H, _STEP = 20, 0.25


def _point_mass_transitions(seed: int, episodes: int = 200):
    """x' = x + 0.25 a, r = −|x'|, x₀ ~ U(−2, 2), 20-step episodes (timeouts), uniform random actions."""
    rng = np.random.default_rng(seed)
    x0 = rng.uniform(-2, 2, episodes)
    a = rng.uniform(-1, 1, (episodes, _H))
    x = x0[:, None] + _STEP * np.concatenate([np.zeros((episodes, 1)), np.cumsum(a, axis=1)], axis=1)
    obs, nxt = x[:, :-1].reshape(-1, 1), x[:, 1:].reshape(-1, 1)
    timeouts = np.zeros((episodes, _H), dtype=bool)
    timeouts[:, -1] = True
    T = obs.shape[0]
    return transitions_from_arrays(obs, a.reshape(-1, 1), -np.abs(nxt[:, 0]), np.zeros(T), timeouts.reshape(-1), nxt)


def _point_mass_return(policy_fn) -> float:
    x = np.linspace(-2, 2, 41)
    total = np.zeros_like(x)
    for _ in range(_H):
        x = x + _STEP * np.clip(np.asarray(policy_fn(x[:, None].astype(np.float32)))[:, 0], -1, 1)
        total -= np.abs(x)
    return float(total.mean())


@pytest.mark.slow
def test_iql_near_optimal_on_point_mass_and_zero_reward_is_not():
    """Optimum: a = clip(−x / 0.25, ±1) (reach 0, stay). The data are a random walk, so
    behaviour cloning — what zero-reward IQL reduces to — stays put on average."""
    tr = _point_mass_transitions(0)
    r_opt = _point_mass_return(lambda o: np.clip(-o / _STEP, -1, 1))
    r_stay = _point_mass_return(lambda o: np.zeros_like(o))
    cfg = IQLConfig(hidden=(64, 64), discount=0.9, num_steps=2000, learning_rate=1e-3)
    scores = {}
    for name, rewards in (("gt", transform_rewards(tr.rewards)[0]), ("zero", np.zeros(tr.size))):
        data, mu, sd = iql.data_from_transitions(tr, rewards)
        state = iql.init(jax.random.key(0), 1, 1, cfg, obs_mean=mu, obs_std=sd)
        state, _ = _train(jax.random.key(1), state, data, 2000, cfg)
        ret = _point_mass_return(lambda o: iql.act(iql.policy_of(state), o))
        scores[name] = 100 * (ret - r_stay) / (r_opt - r_stay)
    assert scores["gt"] >= 85.0, scores
    assert abs(scores["zero"]) <= 20.0, scores


def test_policy_save_load_roundtrip(tmp_path):
    cfg = IQLConfig(hidden=(8, 8))
    state = iql.init(jax.random.key(3), 4, 2, cfg, obs_mean=np.arange(4.0), obs_std=np.full(4, 2.0))
    pol = iql.policy_of(state)
    back = iql.load_policy(iql.save_policy(tmp_path / "p" / "policy.npz", pol))
    obs = np.random.default_rng(0).normal(size=(5, 4)).astype(np.float32)
    np.testing.assert_array_equal(np.asarray(iql.act(pol, obs)), np.asarray(iql.act(back, obs)))
    assert np.asarray(iql.act(pol, obs)).shape == (5, 2)


def test_train_vmaps_over_seeds_and_reward_sources_without_cross_talk():
    """The device version batches seeds × reward sources with vmap: swapping two batch
    members must swap their results exactly (one compiled program, called twice)."""
    cfg = IQLConfig(hidden=(8,), batch_size=16, num_steps=10)
    base = _bandit_data(64)

    @jax.jit
    @jax.vmap
    def run(k, r):
        state = iql.init(k, 1, 1, cfg)
        return iql.train(k, state, base._replace(rewards=r), 10, cfg)

    keys = jax.random.split(jax.random.key(0), 2)
    rewards = jnp.stack([base.rewards, jnp.zeros_like(base.rewards)])  # GT-like and Zero
    states, info = run(keys, rewards)
    swapped, _ = run(keys[::-1], rewards[::-1])
    assert info.critic_loss.shape == (2, 10)
    for a, b in zip(jax.tree_util.tree_leaves(states), jax.tree_util.tree_leaves(swapped)):
        np.testing.assert_allclose(np.asarray(a)[::-1], np.asarray(b), rtol=1e-5, atol=1e-6)
    assert not np.allclose(np.asarray(states.critic[0][0][0]), np.asarray(states.critic[0][0][1]))
