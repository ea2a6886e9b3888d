"""The loop: pure step functions compiled once, never asking twice, determinism, random
querying as an acquisition like the others, and active/random runs paired by seed."""

import jax
import numpy as np

from prefekf import build_method, compile_steps, make_steps, prepare_task, run_loop
from prefekf.learning.config import RunConfig

CFG = RunConfig(dataset="synthetic", segment_length=10, pool_size=2000, test_size=500, budget=10, num_samples=8,
                subspace_dim=20, warmup=8)


def test_loop_never_asks_twice_and_exhausts_the_pool(synth):
    cfg = CFG.replace(pool_size=25, budget=25, method="ekf")
    task = prepare_task(cfg, synth)
    model, method = build_method(cfg, synth.obs_dim, task.max_len)
    res = run_loop(cfg, task, model, method)
    assert sorted(res.asked.tolist()) == list(range(25))
    rnd = run_loop(cfg.replace(acquisition="random"), task, model, method)
    assert sorted(rnd.asked.tolist()) == list(range(25))


def test_same_seed_same_results(synth):
    cfg = CFG.replace(budget=6)
    outs = []
    for _ in range(2):
        task = prepare_task(cfg, synth)
        model, method = build_method(cfg, synth.obs_dim, task.max_len)
        outs.append(run_loop(cfg, task, model, method))
    assert outs[0].asked.tolist() == outs[1].asked.tolist()
    assert [r["test_loglik"] for r in outs[0].rows] == [r["test_loglik"] for r in outs[1].rows]
    task3 = prepare_task(cfg.replace(seed=1), synth)
    assert not np.array_equal(task3.pool.a_start, prepare_task(cfg, synth).pool.a_start)


def test_active_and_random_runs_share_the_warm_up_and_its_draws(synth):
    cfg = CFG.replace(budget=3, pool_size=400, test_size=150)
    task = prepare_task(cfg, synth)
    model, method = build_method(cfg, synth.obs_dim, task.max_len)
    active = run_loop(cfg, task, model, method).rows
    random = run_loop(cfg.replace(acquisition="random"), task, model, method).rows
    for k in ("test_loglik", "test_acc", "ece", "brier"):
        assert abs(active[0][k] - random[0][k]) < 1e-6, k  # same belief, same M draws at step 0
    assert active[1]["query_index"] != random[1]["query_index"] or active[1]["query_score"] != random[1]["query_score"]


def test_step_functions_compile_once_and_drive_one_answer_at_a_time(synth):
    """The same steps a server drives: init, then any label for any query, then the fused
    pass returns the next query and the test predictive."""
    cfg = CFG.replace(budget=4, pool_size=300, test_size=100)
    task = prepare_task(cfg, synth)
    model, method = build_method(cfg, synth.obs_dim, task.max_len)
    steps = make_steps(cfg, task, model, method)
    key = jax.random.key(0)
    compiled, _, compile_s = compile_steps(steps, key, task.warmup_pairs(), task.pool_pair(0), task.pool.size)
    # amortised scoring (the default) takes every predictive from the weighted draws, so
    # the test-only pass is not compiled ahead; exact scoring needs it for the last step
    assert set(compile_s) == {"init", "update", "acquire"}
    exact_steps = make_steps(cfg.replace(scoring="exact"), task, model, method)
    assert set(compile_steps(exact_steps, key, task.warmup_pairs(), task.pool_pair(0), task.pool.size)[2]) == {
        "init", "update", "evaluate", "acquire"}
    belief = compiled.init(key, task.warmup_pairs())
    asked = np.zeros(task.pool.size, bool)
    for answer in (1.0, 0.5, 0.0):  # a person's answers, an "equal" among them
        idx, score, test_p = compiled.acquire_evaluate(key, key, belief, asked)
        assert not asked[int(idx)] and test_p.shape == (task.test.size,) and np.isfinite(float(score))
        asked[int(idx)] = True
        belief, info = compiled.update(key, belief, task.pool_pair(int(idx), label=answer))
        assert np.isfinite(float(info.predicted_prob))
