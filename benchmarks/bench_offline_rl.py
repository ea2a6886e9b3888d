"""Offline RL on learned rewards (issue 13): GT vs Zero vs learned rewards, many runs in
one vmapped IQL program.

    python benchmarks/bench_offline_rl.py --task halfcheetah-replay --seeds 0 1 2 \
        --learned ekf-infogain=runs/evidence/learn/ekf_infogain_seed{seed} \
        --steps 100000 --eval-every 10000 --out benchmarks/results/offline-rl-replay.json
    python benchmarks/bench_offline_rl.py --quick      # tiny sizes, to check the script

Every (reward source, seed) pair is one IQL run; all runs share the dataset and one
compiled ``jax.vmap`` of :func:`prefekf.offline_rl.iql.train` over their states, keys
and reward arrays (terminal values folded into the rewards with
:func:`prefekf.offline_rl.absorbing_rewards`, so sources with different floors share the
program). Sources: ``gt`` (the file's rewards), ``zero``, and each ``--learned
LABEL=PATTERN`` (a run directory per seed, ``{seed}`` replaced by the IQL seed: the
reward learned with seed s trains the IQL run of seed s). Rewards go through the one
transform of :mod:`prefekf.offline_rl.reward_transform`. Every ``--eval-every`` steps
all policies are evaluated in lockstep (E episodes each, the same reset seeds for every
run of an evaluation). The vmapped state is checkpointed after every evaluation next to
``--out``; re-running the same command resumes from it. Prints a table; writes JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from prefekf.datasets import generate_builtin
from prefekf.offline_rl import (
    absorbing_rewards,
    env_id_of,
    episode_seeds,
    evaluate_policy,
    iql,
    load_reward,
    load_transitions,
    normalized_score,
    reference_scores,
    transform_rewards,
)

HERE = Path(__file__).resolve().parent


def _sources(args: argparse.Namespace, tr) -> list[dict]:
    """One dict per run: label, seed, transformed rewards (terminal value folded in)."""
    runs = []
    zero = np.zeros(tr.size, np.float32)
    for seed in args.seeds:
        for label in ["gt", "zero", *[spec.split("=", 1)[0] for spec in args.learned]]:
            if label == "gt":
                raw, src = tr.rewards, "file rewards"
            elif label == "zero":
                raw, src = zero, "zeros"
            else:
                pattern = dict(s.split("=", 1) for s in args.learned)[label]
                src = pattern.format(seed=seed)
                raw = load_reward(src).mean(tr.obs)
            r, t = transform_rewards(raw)
            runs.append({"label": label, "seed": seed, "source": src, "floor": t.floor, "mean": t.mean, "std": t.std,
                         "rewards": absorbing_rewards(r, tr.dones, t.floor, args.discount)})
    return runs


def _save_state(path: Path, state, meta: dict) -> None:
    leaves = jax.tree.leaves(state)
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez(tmp, *[np.asarray(x) for x in leaves])
    os.replace(tmp, path)
    path.with_suffix(".json").write_text(json.dumps(meta))


def _load_state(path: Path, like):
    if not path.is_file() or not path.with_suffix(".json").is_file():
        return None, None
    meta = json.loads(path.with_suffix(".json").read_text())
    with np.load(path) as z:
        leaves = [jnp.asarray(z[f"arr_{i}"]) for i in range(len(z.files))]
    return jax.tree.unflatten(jax.tree.structure(like), leaves), meta


def export_runs(results: list[Path], dest: Path) -> None:
    """Write one offline-RL run directory per (source, seed) of the result files (JSON
    written by this script, with their checkpoints next to them for the policies), so
    that ``prefekf report DEST`` gives curves, tables, tests and rliable aggregates."""
    from prefekf.experiments.rundir import RunWriter
    from prefekf.experiments.sweeps.presets import task_label

    for res_path in results:
        res = json.loads(res_path.read_text())
        ckpt = res_path.with_name(res_path.stem + ".ckpt.npz")
        leaves = None
        if ckpt.is_file():
            with np.load(ckpt) as z:
                leaves = [z[f"arr_{i}"] for i in range(len(z.files))]
        for j, row in enumerate(res["rows"]):
            label, seed = row["label"], row["seed"]
            if label in ("gt", "zero"):
                src = {"source": label}
            else:
                cfg = json.loads((Path(row["source"]) / "config.json").read_text())
                src = {"source": "learned", "method": cfg["method"]["name"], "acquisition": cfg["acquisition"]["name"],
                       "run_dir": row["source"]}
            rows = [{k: c[k] for k in ("step", "return_mean", "return_std", "normalized_score")} for c in row["curve"]]
            d = dest / "runs" / task_label(res["task"]) / f"{label}_seed{seed}"
            config = {"dataset": res["task"], "reward": row["source"] if label not in ("gt", "zero") else label, "seed": seed,
                      "steps": rows[-1]["step"], "benchmark": res_path.name}
            summary = {"reward": src, "reward_transform": {"mean": row["mean"], "std": row["std"], "floor": row["floor"]},
                       "machine": res["machine"], "steps_per_s_all_runs": res["steps_per_s_all_runs"], "runs_vmapped": res["runs"]}
            arrays = {}
            if leaves is not None:  # the actor MLP is the first leaves of IQLState: (W, b) per layer, then log_std
                n_layers = 3
                for i in range(n_layers):
                    arrays[f"W{i}"], arrays[f"b{i}"] = leaves[2 * i][j], leaves[2 * i + 1][j]
                arrays["obs_mean"], arrays["obs_std"] = leaves[-3][j], leaves[-2][j]  # IQLState's last fields: mean, std, step
            with RunWriter.open(d, overwrite=True, kind="offline-rl") as w:
                w.complete(config=config, rows=rows, columns=list(rows[0]), summary=summary, posterior=None,
                           arrays={"policy.npz": arrays} if arrays else None, csv_columns=list(rows[0]))
    print(f"exported run directories to {dest}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--task", default="halfcheetah-replay")
    ap.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    ap.add_argument("--learned", nargs="*", default=[], help="LABEL=RUN_DIR_PATTERN with {seed}")
    ap.add_argument("--steps", type=int, default=100_000)
    ap.add_argument("--eval-every", type=int, default=10_000)
    ap.add_argument("--episodes", type=int, default=5)
    ap.add_argument("--discount", type=float, default=0.99)
    ap.add_argument("--lr-decay", default="all", choices=["all", "actor", "none"])
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--export", type=Path, default=None, help="write offline-RL run directories from --results JSON files")
    ap.add_argument("--results", type=Path, nargs="*", default=[])
    args = ap.parse_args()
    if args.export is not None:
        export_runs(args.results, args.export)
        return
    if args.quick:
        args.steps, args.eval_every, args.episodes, args.seeds = 400, 200, 2, [0]
    out = args.out or HERE / "results" / f"offline-rl-{args.task}-{time.strftime('%Y%m%d-%H%M')}{'-quick' if args.quick else ''}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    ckpt = out.with_name(out.stem + ".ckpt.npz")

    path = generate_builtin(args.task)
    tr = load_transitions(path)
    env_id, refs = env_id_of(path), reference_scores(path)
    runs = _sources(args, tr)
    R = len(runs)
    cfg = iql.IQLConfig(num_steps=args.steps, discount=args.discount, lr_decay=args.lr_decay)
    data, mu, sd = iql.data_from_transitions(tr, np.zeros(tr.size, np.float32))
    data = data._replace(rewards=jnp.asarray(np.stack([r["rewards"] for r in runs])))
    init = jax.jit(jax.vmap(lambda k: iql.init(k, tr.obs_dim, tr.act_dim, cfg, obs_mean=mu, obs_std=sd)))
    state = init(jax.vmap(jax.random.key)(jnp.asarray([r["seed"] for r in runs])))
    axes = iql.IQLData(obs=None, actions=None, rewards=0, next_obs=None, dones=None)
    train = jax.jit(jax.vmap(lambda k, s, d: iql.train(k, s, d, args.eval_every, cfg), in_axes=(0, 0, axes)))
    act = jax.jit(jax.vmap(iql.act))

    loaded, meta = _load_state(ckpt, state)
    if loaded is not None and meta.get("labels") == [f"{r['label']}/{r['seed']}" for r in runs] and meta.get("steps") == args.steps:
        state, curves, t_train, done = loaded, meta["curves"], meta["train_s"], meta["done"]
        print(f"resuming at step {done * args.eval_every}", flush=True)
    else:
        curves, t_train, done = [[] for _ in runs], 0.0, 0
    machine = {"date": time.strftime("%Y-%m-%d %H:%M"), "platform": platform.platform(), "cpu_count": os.cpu_count(),
               "jax": jax.__version__, "backend": jax.default_backend(), "loadavg_start": os.getloadavg()[0]}
    E = args.episodes
    for i in range(done, args.steps // args.eval_every):
        keys = jax.vmap(lambda s: jax.random.fold_in(jax.random.fold_in(jax.random.key(1000 + s), i), 7))(
            jnp.asarray([r["seed"] for r in runs]))
        t0 = time.perf_counter()
        state, info = train(keys, state, data)
        jax.block_until_ready(state)
        dt = time.perf_counter() - t0
        t_train += dt
        pol = iql.policy_of(state)
        seeds = np.tile(episode_seeds(10_000 + i, E), R)
        res = evaluate_policy(env_id, lambda o: np.asarray(act(pol, o.reshape(R, E, -1))).reshape(R * E, -1), R * E,
                              reset_seeds=seeds)
        rets = res.returns.reshape(R, E)
        for j in range(R):
            score = normalized_score(rets[j], refs.r_random, refs.r_best) if refs else None
            curves[j].append({"step": (i + 1) * args.eval_every, "return_mean": float(rets[j].mean()),
                              "return_std": float(rets[j].std()),
                              "normalized_score": None if score is None else float(np.mean(score)),
                              "q_mean": float(info.q_mean[j, -1]), "adv_mean": float(np.mean(info.adv_mean[j]))})
        line = " ".join(f"{r['label']}/{r['seed']}={c[-1]['normalized_score']:.1f}" for r, c in zip(runs, curves))
        print(f"step {(i + 1) * args.eval_every}: {R * args.eval_every / dt:.0f} steps/s (all runs) | {line}", flush=True)
        _save_state(ckpt, state, {"labels": [f"{r['label']}/{r['seed']}" for r in runs], "steps": args.steps,
                                  "curves": curves, "train_s": t_train, "done": i + 1})
        rows = [{k: v for k, v in r.items() if k != "rewards"} | {"curve": c} for r, c in zip(runs, curves)]
        machine["loadavg_end"] = os.getloadavg()[0]
        out.write_text(json.dumps({"machine": machine, "args": {k: str(v) for k, v in vars(args).items()}, "task": args.task,
                                   "env_id": env_id, "r_random": refs.r_random if refs else None,
                                   "r_best": refs.r_best if refs else None, "runs": R, "train_s": t_train,
                                   "steps_per_s_all_runs": R * (i + 1) * args.eval_every / max(t_train, 1e-9),
                                   "rows": rows}, indent=1))
    print(f"\nwrote {out}")


if __name__ == "__main__":
    main()
