"""Offline RL on learned rewards: IQL on ground-truth, zero and learned rewards of one
dataset, every (reward source, seed) one run, all runs trained together in one program.

    python benchmarks/bench_offline_rl.py --task halfcheetah-replay --seeds 0 1 2 \
        --learned ekf-infogain=runs/learn/ekf_infogain_seed{seed} \
        --steps 30000 --eval-every 5000 --out benchmarks/results/offline-rl-replay.json
    python benchmarks/bench_offline_rl.py --quick      # tiny sizes, to check the script
    python benchmarks/bench_offline_rl.py --export DIR --results FILE.json [...]   # run directories from results files

Sources: ``gt`` (the file's rewards), ``zero``, and each ``--learned LABEL=PATTERN`` (a
reward-learning run directory per seed, ``{seed}`` replaced by the IQL seed: the reward
learned with seed s trains the IQL run of seed s). Every source goes through the one
reward transform (:mod:`prefekf.offline_rl.reward_transform`). The runs share the dataset
and one compiled ``jax.vmap`` of IQL (:func:`prefekf.offline_rl.multirun.train_runs`,
terminal values folded into the rewards) with the paired key schedule
(:func:`~prefekf.offline_rl.multirun.paired_schedule`: every run of an evaluation is reset
with the same seeds). Every ``--eval-every`` steps all policies are evaluated in lockstep
(``--episodes`` each).

Output: the JSON ``--out`` (rewritten after every evaluation: per run its source, reward
transform and curve) and, next to it, the folder ``--out`` without ``.json``: its
``checkpoint/`` holds the program after the last evaluation (re-running the same command
resumes from it) and, once training ends, ``runs/<task>/<label>_seed<seed>/`` one
offline-RL run directory per run, so ``prefekf report FOLDER`` gives the curves, tables,
tests and rliable aggregates. ``--export`` writes such run directories (without policies)
from results files alone. Uses ``common.py`` beside it (a sibling import).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path
from typing import Any

from common import Results
from prefekf.experiments.rundir import RunDirError, RunWriter, read_run
from prefekf.experiments.sweeps.presets import task_label
from prefekf.offline_rl import env_id_of, iql, load_transitions, read_file_attrs, reference_scores, transform_rewards
from prefekf.offline_rl.multirun import FolderCheckpoints, RunSpec, paired_schedule, train_runs
from prefekf.offline_rl.relabel import resolve_dataset
from prefekf.offline_rl.runner import CSV_COLUMNS, finish_run_dir, load_reward_source

#: What one point of a curve in the JSON keeps of a run's metrics row.
CURVE_KEYS = ("step", "return_mean", "return_std", "normalized_score", "q_mean", "adv_mean")


def _sources(args: argparse.Namespace, tr, path: Path) -> tuple[list[dict[str, Any]], list[RunSpec]]:
    """Per run (seed-major: gt, zero, then the learned labels): its record for the JSON
    and its :class:`RunSpec` (transformed rewards, floor, paired schedule)."""
    learned = dict(spec.split("=", 1) for spec in args.learned)
    records, specs = [], []
    for seed in args.seeds:
        for label in ["gt", "zero", *learned]:
            if label in ("gt", "zero"):
                reward, src = label, {"gt": "file rewards", "zero": "zeros"}[label]
            else:
                reward = src = learned[label].format(seed=seed)
            raw, origin = load_reward_source(reward, tr, dataset=args.task, path=path)
            r, t = transform_rewards(raw)
            records.append({"label": label, "seed": seed, "source": src, "floor": t.floor, "mean": t.mean, "std": t.std,
                            **{k: origin[k] for k in ("method", "acquisition") if k in origin}})
            specs.append(RunSpec(f"{label}/{seed}", seed, r, t.floor, paired_schedule(seed)))
    return records, specs


def _payload(args: argparse.Namespace, env_id: str, refs, records: list[dict], rows: list[list[dict]]) -> dict[str, Any]:
    """The JSON's content after the evaluations in ``rows`` (one list per run)."""
    train_s = float(sum(r["train_s"] for r in rows[0]))
    steps = rows[0][-1]["step"] if rows[0] else 0
    return {"args": {k: str(v) for k, v in vars(args).items()}, "task": args.task, "env_id": env_id,
            "r_random": refs.r_random if refs else None, "r_best": refs.r_best if refs else None, "runs": len(records),
            "train_s": train_s, "steps_per_s_all_runs": len(records) * steps / max(train_s, 1e-9),
            "rows": [rec | {"curve": [{k: row[k] for k in CURVE_KEYS} for row in rs]} for rec, rs in zip(records, rows)]}


def write_run_dirs(res: dict[str, Any], dest: Path, name: str, policies: list[iql.Policy] | None = None) -> None:
    """One complete offline-RL run directory per run of a results payload under
    ``dest/runs/<task>/<label>_seed<seed>`` (with ``policy.npz`` when ``policies`` are given)."""
    for j, row in enumerate(res["rows"]):
        label, seed = row["label"], row["seed"]
        if label in ("gt", "zero"):
            src = {"source": label}
        else:  # results files without the reward run's method and acquisition: read them from its run directory
            cfg = {} if "method" in row else read_run(row["source"]).config
            src = {"source": "learned", "method": row.get("method") or cfg["method"]["name"],
                   "acquisition": row.get("acquisition") or cfg["acquisition"]["name"], "run_dir": row["source"]}
        rows = [{k: c[k] for k in CSV_COLUMNS} for c in row["curve"]]
        config = {"dataset": res["task"], "reward": row["source"] if label not in ("gt", "zero") else label, "seed": seed,
                  "steps": rows[-1]["step"], "benchmark": name}
        summary = {"reward": src, "reward_transform": {"mean": row["mean"], "std": row["std"], "floor": row["floor"]},
                   "machine": res["machine"], "steps_per_s_all_runs": res["steps_per_s_all_runs"], "runs_vmapped": res["runs"]}
        with RunWriter.open(dest / "runs" / task_label(res["task"]) / f"{label}_seed{seed}", overwrite=True, kind="offline-rl") as w:
            finish_run_dir(w, config, rows, summary, policies[j] if policies else None)


def _export(results: list[Path], dest: Path) -> None:
    try:
        for res_path in results:
            write_run_dirs(json.loads(res_path.read_text()), dest, res_path.name)
    except RunDirError as e:
        raise SystemExit(f"--export: {e}") from None
    print(f"exported run directories to {dest}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--task", default="halfcheetah-replay", help="built-in task or D4RL-schema file")
    ap.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    ap.add_argument("--learned", nargs="*", default=[], help="LABEL=RUN_DIR_PATTERN with {seed}")
    ap.add_argument("--steps", type=int, default=100_000)
    ap.add_argument("--eval-every", type=int, default=10_000)
    ap.add_argument("--episodes", type=int, default=5)
    ap.add_argument("--discount", type=float, default=0.99)
    ap.add_argument("--lr-decay", default="all", choices=["all", "actor", "none"])
    ap.add_argument("--out", type=Path, default=None, help="results JSON (default benchmarks/results/offline-rl-TASK-DATE.json)")
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--export", type=Path, default=None, help="write offline-RL run directories from --results JSON files")
    ap.add_argument("--results", type=Path, nargs="*", default=[])
    args = ap.parse_args()
    if args.export is not None:
        _export(args.results, args.export)
        return
    if args.quick:
        args.steps, args.eval_every, args.episodes, args.seeds = 400, 200, 2, [0]
    results = Results(f"offline-rl-{task_label(args.task)}", quick=args.quick, path=args.out)
    folder = results.path.with_suffix("")

    path = resolve_dataset(args.task)
    tr = load_transitions(path)
    env_id, refs = env_id_of(path), reference_scores(path)
    records, specs = _sources(args, tr, path)
    cfg = iql.IQLConfig(num_steps=args.steps, discount=args.discount, lr_decay=args.lr_decay)
    program = {"runs": [s.name for s in specs], "eval_every": args.eval_every, "episodes": args.episodes,
               "iql": dataclasses.asdict(cfg), "task": args.task}
    store = FolderCheckpoints(folder / "checkpoint", program)
    if (saved := store.load()) is not None:
        print(f"resuming at step {saved.rows[0][-1]['step']}", flush=True)

    def on_eval(rows: list[list[dict]]) -> None:
        line = " ".join(f"{s.name}=" + (f"{r[-1]['normalized_score']:.1f}" if refs else f"{r[-1]['return_mean']:.0f}")
                        for s, r in zip(specs, rows))
        print(f"step {rows[0][-1]['step']}: {rows[0][-1]['steps_per_s']:.0f} steps/s (all runs) | {line}", flush=True)
        results.data.update(_payload(args, env_id, refs, records, rows))
        results.save()

    res = train_runs(tr, specs, cfg, eval_every=args.eval_every, eval_episodes=args.episodes, env_id=env_id, refs=refs,
                     max_episode_steps=int(read_file_attrs(path).get("max_episode_steps", 1000)), checkpoints=store,
                     on_eval=on_eval)
    results.data.update(_payload(args, env_id, refs, records, [r.rows for r in res.runs]))
    results.save()
    write_run_dirs(results.data, folder, results.path.name, [r.policy for r in res.runs])
    print(f"\nwrote {results.path} and the run directories under {folder / 'runs'}")


if __name__ == "__main__":
    main()
