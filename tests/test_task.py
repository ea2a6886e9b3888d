"""Queries, oracle, task and pool scoring: the correctness traps (disjoint sets, training-only
normalisation, randomised slots, never asking twice) and brute-force references."""

import dataclasses

import jax
import numpy as np
import pytest

from prefekf.learning.config import RunConfig
from prefekf.data.datasets import TrajectoryDataset, make_synthetic
from prefekf import prepare_task
from prefekf.maths.reward_model import RewardMLP, segment_returns
from prefekf.data.oracles import BTOracle, bt_labels, flip_rate
from prefekf.data.pair_scoring import build_pair_index, make_pair_prob_fn
from prefekf.data.pairs import QueryError, QuerySet, gather_segments, touched_states

CFG = RunConfig(dataset="synthetic", segment_length=10, pool_size=2000, test_size=500, budget=10, num_samples=8,
                subspace_dim=20, warmup=8)


@pytest.fixture(scope="module")
def synth():
    return make_synthetic(seed=0)


def _soar_like(n_s=12, n_f=9, seed=0):
    rng = np.random.default_rng(seed)
    n = n_s + n_f
    lengths = rng.integers(20, 31, n)
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])
    obs = rng.normal(size=(lengths.sum(), 7)).astype(np.float32)
    success = np.arange(n) < n_s
    obs[np.repeat(success, lengths), 0] += 1.0  # successes are distinguishable
    return TrajectoryDataset("soar-like", obs, np.zeros(lengths.sum(), np.float32), starts, lengths, success=success, kind="soar", source="mem")


TRAJ = CFG.replace(test_split="trajectories")


def test_normalisation_uses_training_trajectories_only(synth):
    task = prepare_task(TRAJ, synth)
    rows = np.concatenate([np.arange(synth.starts[t], synth.starts[t] + synth.lengths[t]) for t in task.train_traj])
    np.testing.assert_allclose(task.normalizer.mean, synth.observations[rows].mean(0), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(task.normalizer.std, synth.observations[rows].std(0), rtol=1e-5)
    # Corrupting the held-out trajectories must not move the statistics.
    obs = synth.observations.copy()
    for t in task.test_traj:
        obs[synth.starts[t] : synth.starts[t] + synth.lengths[t]] += 1000.0
    moved = dataclasses.replace(synth, observations=obs)
    task2 = prepare_task(TRAJ, moved)
    np.testing.assert_array_equal(task2.test_traj, task.test_traj)
    np.testing.assert_array_equal(task2.normalizer.mean, task.normalizer.mean)
    np.testing.assert_array_equal(task2.normalizer.std, task.normalizer.std)


def test_normalisation_with_held_out_pairs_uses_training_segments_only():
    # Long trajectories, few short segments: some states lie only in test segments.
    ds = make_synthetic(seed=1)
    cfg = CFG.replace(pool_size=40, test_size=40, warmup=4)
    task = prepare_task(cfg, ds)
    assert task.mode == "segments"
    covered = np.zeros(ds.observations.shape[0], bool)
    for q in (task.pool, task.warmup):
        for st, ln in ((q.a_start, q.a_len), (q.b_start, q.b_len)):
            for a, n in zip(st, ln):
                covered[a : a + n] = True
    test_only = np.zeros_like(covered)
    for st, ln in ((task.test.a_start, task.test.a_len), (task.test.b_start, task.test.b_len)):
        for a, n in zip(st, ln):
            test_only[a : a + n] = True
    test_only &= ~covered
    assert test_only.sum() > 0  # the case the test is about
    np.testing.assert_allclose(task.normalizer.mean, ds.observations[covered].mean(0), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(task.normalizer.std, ds.observations[covered].std(0), rtol=1e-5)
    # Corrupting the states only test pairs see must not move the statistics, nor the pairs.
    obs = ds.observations.copy()
    obs[test_only] += 1000.0
    task2 = prepare_task(cfg, dataclasses.replace(ds, observations=obs))
    np.testing.assert_array_equal(task2.test.a_start, task.test.a_start)
    np.testing.assert_array_equal(task2.normalizer.mean, task.normalizer.mean)
    np.testing.assert_array_equal(task2.normalizer.std, task.normalizer.std)


def test_clipped_normalisation_bounds_the_features_and_keeps_the_statistics(synth):
    """``task.normalize="clip"``: the z-score of the same statistics, clipped at ±k (k
    small here so the synthetic data's tails are cut); the default is the plain z-score."""
    plain = prepare_task(CFG, synth)
    clipped = prepare_task(CFG.replace(**{"task.normalize": "clip", "task.normalize_clip": 1.5}), synth)
    np.testing.assert_array_equal(clipped.normalizer.mean, plain.normalizer.mean)
    np.testing.assert_array_equal(clipped.normalizer.std, plain.normalizer.std)
    z = (synth.observations.astype(np.float64) - plain.normalizer.mean) / plain.normalizer.std
    np.testing.assert_allclose(np.asarray(plain.states), z, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(np.asarray(clipped.states), np.clip(z, -1.5, 1.5), rtol=1e-5, atol=1e-5)
    assert np.abs(z).max() > 1.6 and np.abs(np.asarray(clipped.states)).max() <= 1.5
    np.testing.assert_array_equal(clipped.pool.a_start, plain.pool.a_start)  # only the features change
    with pytest.raises(ValueError, match="normalize"):
        CFG.replace(**{"task.normalize": "quantile"})


def test_held_out_pairs_are_disjoint_from_pool_and_warmup(synth):
    task = prepare_task(CFG, synth)
    both = QuerySet.concatenate([task.warmup, task.pool])
    key = lambda q: {tuple(sorted(k)) for k in zip(q.a_start.tolist(), q.b_start.tolist())}
    train, test = key(both), key(task.test)
    assert len(train) == both.size and len(test) == task.test.size  # distinct within each set
    assert train.isdisjoint(test)
    # the paper's protocol: test pairs come from the same trajectories as the pool
    assert set(task.test.a_traj) & (set(task.pool.a_traj) | set(task.pool.b_traj))


def test_soar_held_out_pairs_default_sizes():
    ds = _soar_like()  # 12 x 9 = 108 (success, failure) pairs
    task = prepare_task(CFG.replace(pool_size=None, test_size=None, warmup=4), ds)
    assert task.test.size == 108 // 5 and task.pool.size == 108 - 4 - 108 // 5
    keys = lambda q: set(zip(np.minimum(q.a_traj, q.b_traj).tolist(), np.maximum(q.a_traj, q.b_traj).tolist()))
    assert keys(task.test).isdisjoint(keys(QuerySet.concatenate([task.warmup, task.pool])))
    with pytest.raises(QueryError, match="pool_size"):
        prepare_task(CFG.replace(pool_size=100, test_size=None, warmup=4), ds)
    with pytest.raises(QueryError, match="test_size=105"):
        prepare_task(CFG.replace(pool_size=None, test_size=105, warmup=4), ds)


def test_pool_test_disjoint_and_pairs_distinct(synth):
    task = prepare_task(TRAJ, synth)
    pool_trajs = set(task.pool.a_traj) | set(task.pool.b_traj) | set(task.warmup.a_traj) | set(task.warmup.b_traj)
    test_trajs = set(task.test.a_traj) | set(task.test.b_traj)
    assert pool_trajs.isdisjoint(test_trajs)
    assert test_trajs <= set(task.test_traj.tolist())
    both = QuerySet.concatenate([task.warmup, task.pool])
    keys = {tuple(sorted(k)) for k in zip(both.a_start.tolist(), both.b_start.tolist())}
    assert len(keys) == both.size  # no pair twice, warm-up pairs not in the pool
    # segments stay inside their trajectory
    for st, tr in ((both.a_start, both.a_traj), (both.b_start, both.b_traj)):
        assert np.all(st >= synth.starts[tr]) and np.all(st + 10 <= synth.starts[tr] + synth.lengths[tr])


def test_soar_slots_are_randomised():
    ds = _soar_like()
    task = prepare_task(CFG.replace(pool_size=None, test_size=None, warmup=4), ds)
    assert task.mode == "success_failure"
    both_y = np.concatenate([task.warmup_y, task.pool_y])
    both = QuerySet.concatenate([task.warmup, task.pool])
    # the label says which slot holds the success
    np.testing.assert_array_equal(both_y == 1.0, ds.success[both.a_traj])
    assert np.all(ds.success[both.a_traj] != ds.success[both.b_traj])
    assert 0.35 < both_y.mean() < 0.65 and 0.2 < task.test_y.mean() < 0.8
    assert task.flip_rate == 0.0


def test_size_errors_name_the_field(synth):
    with pytest.raises(QueryError, match="budget=3000"):
        prepare_task(CFG.replace(budget=3000), synth)
    with pytest.raises(QueryError, match="pool_size"):
        prepare_task(CFG.replace(pool_size=10**9), synth)
    with pytest.raises(QueryError, match="segment_length"):
        prepare_task(CFG.replace(segment_length=10_000), synth)
    with pytest.raises(QueryError, match="test_size"):
        prepare_task(TRAJ.replace(pool_size=None, test_size=10**4, warmup=0), _soar_like())
    with pytest.raises(QueryError, match="test_size"):
        prepare_task(CFG.replace(pool_size=None, test_size=10**4, warmup=0), _soar_like())


def test_oracle_labels_follow_bradley_terry():
    rng = np.random.default_rng(0)
    ra, rb = rng.uniform(0, 1, 200_000), rng.uniform(0, 1, 200_000)
    o = BTOracle(beta=7.0, center=0.0, scale=1.0)
    p = o.probs(ra, rb)
    np.testing.assert_allclose(p, 1 / (1 + np.exp(-7 * (ra - rb))))
    y = bt_labels(3, p)
    np.testing.assert_array_equal(y, bt_labels(3, p))  # deterministic
    # measured flip rate = expected BT mistake probability
    expected = np.mean(np.where(ra > rb, 1 - p, p))
    assert flip_rate(y, ra, rb) == pytest.approx(expected, abs=3e-3)


def test_oracle_normalisation():
    from prefekf.data.oracles import fit_bt_oracle

    ra, rb = np.array([0.0, 2.0, 4.0]), np.array([6.0, 8.0, 10.0])
    z = fit_bt_oracle(ra, rb, 7.0, "zscore")
    assert z.scale == pytest.approx(np.std([0, 2, 4, 6, 8, 10])) and z.center == pytest.approx(5.0)
    mm = fit_bt_oracle(ra, rb, 7.0, "minmax")
    assert mm.scale == 10.0
    np.testing.assert_allclose(mm.probs(np.array([10.0]), np.array([0.0])), 1 / (1 + np.exp(-7.0)))


def test_flip_rate_is_reported(synth):
    task = prepare_task(CFG, synth)
    assert 0.0 < task.flip_rate < 0.3


def test_pool_probabilities_match_brute_force():
    """The prefix-sum scorer equals a direct forward pass per (query, model) — including
    variable-length segments and trajectory boundaries."""
    ds = _soar_like()
    x = ds.observations
    rng = np.random.default_rng(1)
    n = 300
    ta, tb = rng.integers(0, ds.num_trajectories, n), rng.integers(0, ds.num_trajectories, n)
    la, lb = rng.integers(1, 20, n), rng.integers(1, 20, n)
    sa = ds.starts[ta] + rng.integers(0, ds.lengths[ta] - la + 1)
    sb = ds.starts[tb] + rng.integers(0, ds.lengths[tb] - lb + 1)
    qs = QuerySet(sa, la, sb, lb, ta, tb)
    model = RewardMLP(obs_dim=7, hidden=(16, 16))
    thetas = jax.vmap(model.init)(jax.random.split(jax.random.key(0), 6))
    f = jax.jit(make_pair_prob_fn(model, build_pair_index(x, qs, ds.starts), beta=0.7, model_chunk=3, state_chunk=64))
    got = np.asarray(f(thetas))
    xa, ma = gather_segments(x, sa, la, 19)
    xb, mb = gather_segments(x, sb, lb, 19)
    want = np.stack([np.asarray(jax.nn.sigmoid(0.7 * (segment_returns(model, th, xa, ma) - segment_returns(model, th, xb, mb))))
                     for th in thetas], axis=-1)
    np.testing.assert_allclose(got, want, rtol=2e-5, atol=2e-6)


def test_joint_pool_and_test_index_equals_separate_indexes(synth):
    """The loop scores pool and test pairs in one pass over a shared state index; each
    part must equal its own index's probabilities (held-out pairs overlap in states)."""
    task = prepare_task(CFG.replace(pool_size=400, test_size=150), synth)
    model = RewardMLP(obs_dim=synth.obs_dim, hidden=(8, 8))
    thetas = jax.vmap(model.init)(jax.random.split(jax.random.key(2), 5))
    fn = lambda qs: np.asarray(jax.jit(make_pair_prob_fn(model, build_pair_index(task.states, qs, synth.starts), beta=0.1,
                                                         model_chunk=5, state_chunk=128))(thetas))
    joint = fn(QuerySet.concatenate([task.pool, task.test]))
    np.testing.assert_allclose(joint[: task.pool.size], fn(task.pool), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(joint[task.pool.size :], fn(task.test), rtol=1e-5, atol=1e-6)


def test_touched_states_compaction():
    qs = QuerySet(np.array([2, 10]), np.array([3, 2]), np.array([3, 20]), np.array([4, 1]), np.zeros(2, int), np.zeros(2, int))
    rows, reset, remap = touched_states(30, [qs], np.array([0, 4, 15]))
    assert rows.tolist() == [2, 3, 4, 5, 6, 10, 11, 20]
    assert reset.tolist() == [True, False, True, False, False, True, False, True]  # 4 starts a trajectory
    assert remap[10] == 5
