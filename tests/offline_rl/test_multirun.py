"""Many IQL runs in one program (prefekf.offline_rl.multirun): the vmapped program against
separate iql.train runs, a one-run program against the hand-written loop, resume after a
checkpoint, the key schedules, and refusals."""

from __future__ import annotations

import dataclasses

import jax
import numpy as np
import pytest

from prefekf.learning.config import ConfigError
from prefekf.experiments.rundir import RunDirError
from prefekf.offline_rl import absorbing_rewards, episode_seeds, iql, transform_rewards, transitions_from_arrays
from prefekf.offline_rl.multirun import (
    FolderCheckpoints,
    RunSpec,
    chunk_sizes,
    paired_schedule,
    run_schedule,
    train_runs,
)

CFG = iql.IQLConfig(hidden=(8, 8), batch_size=16, num_steps=20)
#: Evaluations in HalfCheetah-v5 (the transitions have its sizes), 4-step episodes.
EVAL = dict(eval_every=10, eval_episodes=1, env_id="HalfCheetah-v5", max_episode_steps=4)
_train = jax.jit(iql.train, static_argnames=("num_steps", "config"))


@pytest.fixture(scope="module")
def tr():
    """200 random HalfCheetah-sized transitions, every 25th terminal (so floors matter)."""
    rng = np.random.default_rng(0)
    T = 200
    terminals = np.zeros(T, bool)
    terminals[24::25] = True
    return transitions_from_arrays(rng.normal(size=(T, 17)), rng.uniform(-1, 1, (T, 6)), rng.normal(size=T), terminals,
                                   next_observations=rng.normal(size=(T, 17)))


def _spec(tr, name, seed, raw, schedule=None):
    r, t = transform_rewards(raw)
    return RunSpec(name, seed, r, t.floor, schedule)


def _runs(tr):
    zero = np.zeros(tr.size)
    return [_spec(tr, "gt/0", 0, tr.rewards), _spec(tr, "zero/0", 0, zero), _spec(tr, "gt/1", 1, tr.rewards, paired_schedule(1))]


def _leaves(policy):
    return [np.asarray(x) for x in jax.tree.leaves(policy)]


@pytest.fixture(scope="module")
def program(tr):
    """Three runs (two reward sources of seed 0, one of seed 1 on the paired schedule) in one program."""
    runs = _runs(tr)
    return runs, train_runs(tr, runs, CFG, **EVAL)


@pytest.mark.slow  # compiles IQL programs: ~10 s on 2 cores
def test_one_vmapped_program_equals_separate_iql_train_runs(tr, program):
    runs, res = program
    assert [r.name for r in res.runs] == ["gt/0", "zero/0", "gt/1"] and res.resumed_at == 0
    assert [[row["step"] for row in r.rows] for r in res.runs] == [[10, 20]] * 3
    cfg = dataclasses.replace(CFG, terminal_reward=0.0)
    for spec, out in zip(runs, res.runs):
        data, mu, sd = iql.data_from_transitions(tr, absorbing_rewards(spec.rewards, tr.dones, spec.floor, cfg.discount))
        state = iql.init(jax.random.key(spec.seed), tr.obs_dim, tr.act_dim, cfg, obs_mean=mu, obs_std=sd)
        for i in range(2):
            state, _ = _train(spec.keys.train_key(i), state, data, 10, cfg)
        for a, b in zip(_leaves(iql.policy_of(state)), _leaves(out.policy)):
            np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
    # the two sources of seed 0 share the initialisation but not the result
    assert not np.allclose(_leaves(res.runs[0].policy)[0], _leaves(res.runs[1].policy)[0])


@pytest.mark.slow  # compiles IQL programs: ~10 s on 2 cores
def test_one_run_program_is_the_plain_iql_loop_and_floors_are_the_terminal_reward(tr):
    spec = _spec(tr, "gt", 3, tr.rewards)
    assert spec.floor < 0 and spec.keys == run_schedule(3)
    res = train_runs(tr, [spec], CFG, **EVAL)
    cfg = dataclasses.replace(CFG, terminal_reward=spec.floor)
    data, mu, sd = iql.data_from_transitions(tr, spec.rewards)
    state = iql.init(jax.random.key(3), tr.obs_dim, tr.act_dim, cfg, obs_mean=mu, obs_std=sd)
    for i in range(2):
        state, info = _train(jax.random.fold_in(jax.random.key(3), i), state, data, 10, cfg)
    # the same keys, data and update order: equal up to float32 rounding (the two are
    # different XLA programs, whose fusions may round differently in the last bit; the
    # tests' XLA settings, tests/conftest.py, do make them differ by one ulp)
    for a, b in zip(_leaves(iql.policy_of(state)), _leaves(res.runs[0].policy)):
        np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-7)
    assert res.runs[0].rows[-1]["q_mean"] == pytest.approx(float(info.q_mean[-1]), rel=1e-6)
    assert res.train_s == pytest.approx(sum(r["train_s"] for r in res.runs[0].rows))


@pytest.mark.slow  # compiles IQL programs: ~10 s on 2 cores
def test_resume_after_a_checkpoint_equals_the_uninterrupted_program(tr, program, tmp_path):
    runs, whole = program

    def die(rows):
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        train_runs(tr, runs, CFG, **EVAL, checkpoints=FolderCheckpoints(tmp_path / "ckpt", {"p": 1}), on_eval=die)
    seen = []
    resumed = train_runs(tr, runs, CFG, **EVAL, checkpoints=FolderCheckpoints(tmp_path / "ckpt", {"p": 1}),
                         on_eval=lambda rows: seen.append(rows[0][-1]["step"]))
    assert resumed.resumed_at == 1 and seen == [20]
    timing = ("train_s", "steps_per_s")
    for a, b in zip(whole.runs, resumed.runs):
        assert [{k: v for k, v in r.items() if k not in timing} for r in a.rows] == \
            [{k: v for k, v in r.items() if k not in timing} for r in b.rows]
        for x, y in zip(_leaves(a.policy), _leaves(b.policy)):
            np.testing.assert_array_equal(x, y)
    with pytest.raises(RunDirError, match="another program"):
        FolderCheckpoints(tmp_path / "ckpt", {"p": 2}).load()
    with pytest.raises(RunDirError, match="other shapes"):  # a checkpoint of three runs does not fit two
        train_runs(tr, runs[:2], CFG, **EVAL, checkpoints=FolderCheckpoints(tmp_path / "ckpt", {"p": 1}))


def test_key_schedules_and_chunks():
    assert chunk_sizes(25, 10) == [10, 10, 5] and chunk_sizes(20, 10) == [10, 10]
    s = run_schedule(2)
    np.testing.assert_array_equal(s.reset_seeds(4, 3), episode_seeds(2 * 100_003 + 4, 3))
    np.testing.assert_array_equal(jax.random.key_data(s.train_key(4)), jax.random.key_data(jax.random.fold_in(jax.random.key(2), 4)))
    p0, p1 = paired_schedule(0), paired_schedule(1)
    np.testing.assert_array_equal(p0.reset_seeds(4, 3), p1.reset_seeds(4, 3))  # paired: the same start states
    expected = jax.random.fold_in(jax.random.fold_in(jax.random.key(1001), 4), 7)
    np.testing.assert_array_equal(jax.random.key_data(p1.train_key(4)), jax.random.key_data(expected))


def test_bad_programs_are_refused_in_one_line(tr):
    good = _spec(tr, "a", 0, tr.rewards)
    cases = [([], CFG, "empty"), ([good, _spec(tr, "a", 1, tr.rewards)], CFG, "unique"),
             ([RunSpec("b", 0, np.zeros(3))], CFG, r"shape \(3,\)"), ([RunSpec("c", 0, np.full(tr.size, np.nan))], CFG, "non-finite"),
             ([good], dataclasses.replace(CFG, num_steps=5), "exceeds")]
    for runs, cfg, match in cases:
        with pytest.raises(ConfigError, match=match) as e:
            train_runs(tr, runs, cfg, **EVAL)
        assert "\n" not in str(e.value)
