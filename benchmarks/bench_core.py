"""Core benchmark: paper-default PreferenceEKF runs (active and random), the acquisition
kernel against this machine's GEMM rate, the EKF update time in isolation, and the
scorer's memory on a 2M-state dataset.

    python benchmarks/bench_core.py                # everything, paper defaults
    python benchmarks/bench_core.py --quick        # small sizes, to check the script

Each measured run executes in its own subprocess so peak memory (ru_maxrss) is per run;
``measured_run`` (the ``run`` child) is also what ``bench_methods.py`` spawns. Prints the
tables and writes benchmarks/results/core-<date>.json. Uses ``common.py`` beside it (a
sibling import).
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time

from common import Results, best_of, child_main, gemm_gflops, markdown_table, run_child


def measured_run(args: dict) -> dict:
    """One ``prefekf.run`` of ``args["config"]``: timings per phase, peak RSS, test metrics."""
    import resource

    import prefekf

    cfg = prefekf.RunConfig(**args["config"])
    t0 = time.perf_counter()
    res = prefekf.run(cfg)
    wall = time.perf_counter() - t0
    rows = res.rows
    b = max(cfg.budget, 1)
    tim = res.summary["timing"]
    return {
        "dataset": res.summary["dataset"]["name"],
        "acquisition": cfg.acquisition.name,
        "method": cfg.method.name,
        "wall_s": wall,
        "total_s": tim["total_s"],
        "compile_s": sum(tim["compile_s"].values()),
        "init_s": tim["init_s"],
        "update_ms_per_label": 1e3 * tim["total_update_s"] / b,
        "acquire_ms_per_label": 1e3 * tim["total_acquire_s"] / b,
        "eval_ms_per_step": 1e3 * tim["total_eval_s"] / len(rows),
        "update_ms_median": 1e3 * sorted(r["update_s"] for r in rows[1:])[len(rows[1:]) // 2] if len(rows) > 1 else 0.0,
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "warmup_loglik": rows[0]["test_loglik"],
        "final_loglik": rows[-1]["test_loglik"],
        "final_acc": rows[-1]["test_acc"],
        "final_ece": rows[-1]["ece"],
        "flip_rate": res.summary["task"]["label_flip_rate_test"],
        "pool_size": res.summary["task"]["pool_size"],
        "num_states": res.summary["dataset"]["num_states"],
        "num_params": res.summary["num_params"],
        "num_samples": res.method.num_samples,
        "info": {k: rows[-1][k] for k in rows[-1] if k.startswith("info_")},
    }


def _child_kernel(args: dict) -> dict:
    """Pool-scoring throughput (useful model FLOPs / s) vs a 2048³ float32 GEMM."""
    import jax
    import jax.numpy as jnp

    import prefekf
    from prefekf.maths.scoring.acquisition import infogain
    from prefekf.data.pair_scoring import build_pair_index, make_pair_prob_fn

    cfg = prefekf.RunConfig(**args["config"])
    task = prefekf.prepare_task(cfg)
    model, _ = prefekf.build_method(cfg, task.dataset.obs_dim, task.max_len)
    idx = build_pair_index(task.states, task.pool, task.dataset.starts)
    m = args["num_samples"]
    thetas = jax.vmap(model.init)(jax.random.split(jax.random.key(0), m))

    gemm_rate = gemm_gflops("float32") * 1e9
    sizes = model.layer_sizes
    flops_per_state = 2 * sum(i * o for i, o in zip(sizes[:-1], sizes[1:]))
    s = idx.states.shape[0]
    useful = flops_per_state * s * m
    out = {"gemm_gflops": gemm_rate / 1e9, "states": s, "pool": task.pool.size, "num_samples": m}
    for mc, sc in args["chunks"]:
        probs_fn = jax.jit(make_pair_prob_fn(model, idx, beta=1.0 / task.max_len, model_chunk=mc, state_chunk=sc))
        t_probs = best_of(probs_fn, thetas)
        rewards_only = jax.jit(lambda th: jax.lax.map(
            lambda t: jax.vmap(model.reward, in_axes=(0, None))(t, jnp.asarray(idx.states[: s - s % sc].reshape(-1, sc, idx.states.shape[1]))),
            th.reshape(-1, mc, th.shape[1])))
        t_rew = best_of(rewards_only, thetas)
        out[f"chunks={mc}x{sc}"] = {"probs_s": t_probs, "rewards_only_s": t_rew,
                                    "probs_gflops": useful / t_probs / 1e9, "rewards_gflops": useful * (s - s % sc) / s / t_rew / 1e9,
                                    "fraction_of_gemm": useful / t_probs / gemm_rate,
                                    "rewards_fraction_of_gemm": useful * (s - s % sc) / s / t_rew / gemm_rate}
    p = probs_fn(thetas)
    out["infogain_s"] = best_of(jax.jit(lambda q: infogain(None, q)), p)
    return out


def _child_update(args: dict) -> dict:
    """One jitted EKF update in isolation (d = subspace_dim), median over distinct labels."""
    import jax
    import numpy as np

    import prefekf

    cfg = prefekf.RunConfig(**args["config"])
    task = prefekf.prepare_task(cfg)
    model, method = prefekf.build_method(cfg, task.dataset.obs_dim, task.max_len)
    warm = task.warmup_pairs()
    k = jax.random.key(0)
    state = jax.jit(lambda k, w: method.init(k, w, 0))(k, warm)
    n = args["n"]
    pairs = [task.pool_pair(i) for i in range(n)]
    up = jax.jit(method.update).lower(k, state, pairs[0]).compile()
    jax.block_until_ready(up(k, state, pairs[0]))
    ts = []
    for p in pairs:
        t0 = time.perf_counter()
        state, _ = up(k, state, p)
        jax.block_until_ready(state)
        ts.append(time.perf_counter() - t0)
    return {"subspace_dim": cfg.method.method_config().subspace_dim, "n": n, "median_ms": 1e3 * float(np.median(ts)), "p90_ms": 1e3 * float(np.quantile(ts, 0.9))}


def _child_memory(args: dict) -> dict:
    """Peak RSS of scoring a 150K-pair pool with M=100 on a 2M-state dataset."""
    import resource

    import jax
    import numpy as np

    import prefekf
    from prefekf.data.datasets import TrajectoryDataset
    from prefekf.data.pair_scoring import build_pair_index, make_pair_prob_fn

    n_traj, length, dim = args["n_traj"], 1000, 17
    rng = np.random.default_rng(0)
    obs = rng.standard_normal((n_traj * length, dim), dtype=np.float32)
    ds = TrajectoryDataset("big", obs, rng.standard_normal(n_traj * length).astype(np.float32),
                           np.arange(n_traj) * length, np.full(n_traj, length), kind="synthetic", source="bench:big")
    base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    cfg = prefekf.RunConfig(dataset="big", pool_size=args["pool"], test_size=1000)
    task = prefekf.prepare_task(cfg, ds)
    model, _ = prefekf.build_method(cfg, dim, task.max_len)
    idx = build_pair_index(task.states, task.pool, ds.starts)
    after_setup = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    f = jax.jit(make_pair_prob_fn(model, idx, beta=0.02, model_chunk=10, state_chunk=4096))
    thetas = jax.vmap(model.init)(jax.random.split(jax.random.key(0), 100))
    t0 = time.perf_counter()
    jax.block_until_ready(f(thetas))
    t1 = time.perf_counter()
    jax.block_until_ready(f(thetas))
    t2 = time.perf_counter()
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    naive_rewards_mb = 100 * idx.states.shape[0] * 4 / 2**20
    naive_hidden_mb = 100 * idx.states.shape[0] * 64 * 4 / 2**20
    return {"num_states": ds.num_states, "touched_states": int(idx.states.shape[0]), "pool": task.pool.size,
            "rss_after_data_mb": base, "rss_after_setup_mb": after_setup, "peak_rss_mb": peak,
            "scoring_extra_mb": peak - after_setup, "first_call_s": t1 - t0, "second_call_s": t2 - t1,
            "naive_M_by_S_rewards_mb": naive_rewards_mb, "naive_vmap_hidden_mb": naive_hidden_mb}


def _spawn(kind: str, args: dict) -> dict:
    return run_child(__file__, kind, args)


RUN_COLUMNS = [("acquisition", "acquisition", "s"), ("total s", "total_s", ".1f"), ("compile s", "compile_s", ".1f"),
               ("update ms/label", "update_ms_per_label", ".2f"), ("acquire ms/label", "acquire_ms_per_label", ".0f"),
               ("eval ms/step", "eval_ms_per_step", ".0f"), ("peak RSS MB", "peak_rss_mb", ".0f"),
               ("warm-up LL", "warmup_loglik", ".4f"), ("final LL", "final_loglik", ".4f"), ("final ECE", "final_ece", ".3f"),
               ("flip rate", "flip_rate", ".3f")]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--dataset", default="default")
    ap.add_argument("--child", nargs=2)
    a = ap.parse_args()
    if child_main(a.child, {"run": measured_run, "kernel": _child_kernel, "memory": _child_memory, "update": _child_update}):
        return

    base = {"dataset": a.dataset, "option_defaults": "paper"}  # paper defaults: the fixed subspace
    if a.quick:
        base.update(pool_size=5000, test_size=500, budget=10, num_samples=20)
    out = Results("core", quick=a.quick)
    results = out.data
    results["runs"] = []
    # generate/cache the dataset outside the timed runs
    subprocess.run([sys.executable, "-m", "prefekf.cli", "datasets", a.dataset if a.dataset != "default" else "halfcheetah-mixed"],
                   check=True, capture_output=True)
    for acq in ("infogain", "random"):
        r = _spawn("run", {"config": {**base, "acquisition": acq}})
        results["runs"].append(r)
    results["kernel"] = _spawn("kernel", {"config": base, "num_samples": 20 if a.quick else 100,
                                          "chunks": [[10, 4096], [20, 4096], [5, 8192]] if not a.quick else [[10, 2048]]})
    results["ekf_update"] = _spawn("update", {"config": {**base, "pool_size": 2000, "test_size": 200}, "n": 20 if a.quick else 200})
    results["memory"] = _spawn("memory", {"n_traj": 50 if a.quick else 2000, "pool": 5000 if a.quick else 150_000})

    m = results["machine"]
    print(f"\nprefekf core benchmark — {m['date']} — {m['cpu']} × {m['cpu_count']} cores\n")
    print(markdown_table(results["runs"], RUN_COLUMNS))
    k = results["kernel"]
    print(f"\nGEMM 2048³ float32: {k['gemm_gflops']:.0f} GFLOP/s; pool {k['pool']} pairs over {k['states']} states, M={k['num_samples']}")
    for key, v in k.items():
        if key.startswith("chunks="):
            print(f"  {key}: pair probs {v['probs_s']:.3f} s = {v['probs_gflops']:.0f} GFLOP/s ({100 * v['fraction_of_gemm']:.0f} % of GEMM); "
                  f"rewards alone {v['rewards_only_s']:.3f} s ({100 * v['rewards_fraction_of_gemm']:.0f} % of GEMM)")
    print(f"  InfoGain over [{k['pool']}, {k['num_samples']}]: {k['infogain_s'] * 1e3:.0f} ms")
    u = results["ekf_update"]
    print(f"\nEKF update alone (d = {u['subspace_dim']}, {u['n']} labels): median {u['median_ms']:.2f} ms, p90 {u['p90_ms']:.2f} ms")
    mm = results["memory"]
    print(f"\nmemory: {mm['num_states']} states ({mm['touched_states']} touched), pool {mm['pool']}, M=100: peak RSS {mm['peak_rss_mb']:.0f} MB "
          f"(after data+setup {mm['rss_after_setup_mb']:.0f} MB; scoring adds {mm['scoring_extra_mb']:.0f} MB; "
          f"an [M, S] reward matrix alone would be {mm['naive_M_by_S_rewards_mb']:.0f} MB, vmap-over-models activations {mm['naive_vmap_hidden_mb']:.0f} MB); "
          f"one scoring pass {mm['second_call_s']:.2f} s")
    print(f"\nwritten {out.save()}")


if __name__ == "__main__":
    main()
