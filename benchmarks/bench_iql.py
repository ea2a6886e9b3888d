"""IQL benchmark: training speed of one run, and whether a dataset discriminates rewards
(GT vs Zero IQL, one run at a time).

    python benchmarks/bench_iql.py speed                      # steps/s, jitted scan of K steps
    python benchmarks/bench_iql.py gt-vs-zero                 # GT vs Zero IQL, normalised scores
    python benchmarks/bench_iql.py gt-vs-zero --tasks halfcheetah-mixed hopper-mixed \
        --seeds 0 1 --steps 100000 --eval-every 25000 --episodes 5
    python benchmarks/bench_iql.py gt-vs-zero --quick         # tiny sizes, to check the script

Both modes use the paper's IQL settings (2×256 networks, batch 256, ...) with the cosine
schedule over the steps actually run, the z-score reward transform for GT (zeros stay
zeros), and the built-in datasets from the cache ($PREFEKF_CACHE_DIR). Prints a table
and writes benchmarks/results/iql-<mode>-<date>.json. Uses ``common.py`` beside it (a
sibling import).
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import os
import time

import jax
import numpy as np

from common import Results, markdown_table

from prefekf.data.datasets import generate_builtin
from prefekf.offline_rl import (
    env_id_of,
    evaluate_policy,
    iql,
    load_transitions,
    normalized_score,
    reference_scores,
    transform_rewards,
)


def _setup(task: str, reward: str, seed: int, cfg: iql.IQLConfig, floor: bool = True):
    """Data and a fresh state; GT gets the z-score and, with ``floor``, its floor as the
    absorbing-state reward after terminals (``floor=False``: the usual terminal target r)."""
    path = generate_builtin(task)
    tr = load_transitions(path)
    if reward == "gt":
        r, t = transform_rewards(tr.rewards)
        if floor:
            cfg = dataclasses.replace(cfg, terminal_reward=t.floor)
    elif reward == "zero":
        r = np.zeros(tr.size, dtype=np.float32)
    else:
        raise ValueError(f"reward must be gt or zero, got {reward!r}")
    data, mu, sd = iql.data_from_transitions(tr, r)
    init = jax.jit(iql.init, static_argnums=(1, 2, 3))
    state = init(jax.random.key(seed), tr.obs_dim, tr.act_dim, cfg, obs_mean=mu, obs_std=sd)
    return path, tr, data, state, cfg


def bench_speed(args: argparse.Namespace) -> list[dict]:
    rows = []
    train = jax.jit(iql.train, static_argnames=("num_steps", "config"))
    for task in args.tasks:
        for hidden in args.hidden:
            cfg = iql.IQLConfig(num_steps=1_000_000, hidden=(hidden, hidden))
            _, tr, data, state, cfg = _setup(task, "gt", 0, cfg)
            t0 = time.perf_counter()
            compiled = train.lower(jax.random.key(0), state, data, num_steps=args.k, config=cfg).compile()
            compile_s = time.perf_counter() - t0
            times = []
            for rep in range(args.reps):
                t0 = time.perf_counter()
                state, _ = compiled(jax.random.key(rep), state, data)
                jax.block_until_ready(state)
                times.append(time.perf_counter() - t0)
            rows.append(
                {
                    "task": task,
                    "hidden": f"2x{hidden}",
                    "batch": cfg.batch_size,
                    "K": args.k,
                    "compile_s": round(compile_s, 2),
                    "steps_per_s_best": round(args.k / min(times), 1),
                    "steps_per_s_median": round(args.k / float(np.median(times)), 1),
                }
            )
            print(rows[-1], flush=True)
    return rows


def run_gt_vs_zero_one(task: str, reward: str, seed: int, args: argparse.Namespace) -> dict:
    cfg = iql.IQLConfig(num_steps=args.steps)
    path, tr, data, state, cfg = _setup(task, reward, seed, cfg, floor=not args.no_floor)
    env_id = env_id_of(path)
    refs = reference_scores(path)
    train = jax.jit(functools.partial(iql.train, num_steps=args.eval_every, config=cfg))
    act = jax.jit(iql.act)
    key = jax.random.key(1000 + seed)
    curve = []
    t_train = 0.0
    for i in range(args.steps // args.eval_every):
        key, k = jax.random.split(key)
        t0 = time.perf_counter()
        state, info = train(k, state, data)
        jax.block_until_ready(state)
        t_train += time.perf_counter() - t0
        pol = iql.policy_of(state)
        res = evaluate_policy(env_id, lambda o: np.asarray(act(pol, o)), args.episodes, seed=10_000 + i)
        score = normalized_score(res.returns, refs.r_random, refs.r_best) if refs else None
        curve.append(
            {
                "step": (i + 1) * args.eval_every,
                "return_mean": float(res.returns.mean()),
                "return_std": float(res.returns.std()),
                "normalized_score": float(np.mean(score)) if score is not None else None,
                "episode_length_mean": float(res.lengths.mean()),
                "q_mean": float(info.q_mean[-1]),
                "adv_mean": float(np.mean(info.adv_mean)),
                "weight_mean": float(np.mean(info.weight_mean)),
            }
        )
        print(task, reward, seed, curve[-1], flush=True)
    return {
        "task": task,
        "reward": reward,
        "seed": seed,
        "steps": args.steps,
        "reward_transform": "zscore+clip10",
        "terminal_reward": cfg.terminal_reward,
        "train_s": round(t_train, 1),
        "steps_per_s": round(args.steps / t_train, 1),
        "r_random": refs.r_random if refs else None,
        "r_best": refs.r_best if refs else None,
        "curve": curve,
    }


def bench_gt_vs_zero(args: argparse.Namespace, save) -> list[dict]:
    rows: list[dict] = []
    for task in args.tasks:
        for seed in args.seeds:
            for reward in args.rewards:
                rows.append(run_gt_vs_zero_one(task, reward, seed, args))
                save(rows)  # partial results survive an interrupted run
    return rows


def _table_gt_vs_zero(rows: list[dict]) -> str:
    steps = [c["step"] for c in rows[0]["curve"]]
    flat = [{"task": r["task"], "reward": r["reward"], "seed": r["seed"], "steps_per_s": r["steps_per_s"],
             **{f"s{c['step']}": c["normalized_score"] if c["normalized_score"] is not None else c["return_mean"]
                for c in r["curve"]}} for r in rows]
    cols = [("task", "task", "s"), ("reward", "reward", "s"), ("seed", "seed", "d"),
            *[(f"{s // 1000}K", f"s{s}", ".1f") for s in steps], ("steps/s", "steps_per_s", "")]
    return markdown_table(flat, cols)


SPEED_COLUMNS = [("task", "task", "s"), ("networks", "hidden", "s"), ("batch", "batch", "d"), ("K", "K", "d"),
                 ("compile s", "compile_s", ""), ("steps/s (best)", "steps_per_s_best", ""),
                 ("steps/s (median)", "steps_per_s_median", "")]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("mode", choices=["speed", "gt-vs-zero"])
    ap.add_argument("--tasks", nargs="+", default=["halfcheetah-mixed"])
    ap.add_argument("--seeds", nargs="+", type=int, default=[0, 1])
    ap.add_argument("--steps", type=int, default=100_000)
    ap.add_argument("--eval-every", type=int, default=25_000)
    ap.add_argument("--episodes", type=int, default=5)
    ap.add_argument("--k", type=int, default=2000, help="steps per jitted scan (speed mode)")
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--hidden", nargs="+", type=int, default=[256])
    ap.add_argument("--no-floor", action="store_true", help="GT terminals bootstrap from 0 (usual) instead of the floor")
    ap.add_argument("--rewards", nargs="+", default=["gt", "zero"], choices=["gt", "zero"])
    ap.add_argument("--quick", action="store_true", help="tiny sizes, to check the script")
    args = ap.parse_args()
    if args.quick:
        args.steps, args.eval_every, args.episodes, args.seeds, args.k, args.reps = 400, 200, 2, [0], 200, 1
    os.environ.setdefault("MPLBACKEND", "Agg")
    out = Results(f"iql-{args.mode}", quick=args.quick)
    out.data["args"] = vars(args)

    def save(rows: list[dict]) -> None:
        out.data["rows"] = rows
        out.save()

    rows = bench_speed(args) if args.mode == "speed" else bench_gt_vs_zero(args, save)
    if args.mode == "speed":
        print("\n" + markdown_table(rows, SPEED_COLUMNS))
    else:
        print("\nnormalised score (100 = the generator's pi_best, 0 = uniform random) at each evaluation")
        print(_table_gt_vs_zero(rows))
    save(rows)
    print(f"\nwrote {out.path}")


if __name__ == "__main__":
    main()
