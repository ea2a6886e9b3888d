"""Maze2D tasks: what generating them costs, what the β = 7 oracle does on them, and what
adding them to the ``main`` sweep preset costs (BENCHMARKS.md, "Maze2D").

Parts (``--part``, repeatable; default all):

* ``generate``: each of the six tasks at the default size, dataset seeds 0 and 1, generated
  afresh (``force``) into ``--cache-dir`` (default prefekf's cache, so later runs reuse the
  files): seconds, file size, episodes, goals reached and abandoned, share of steps with
  sparse reward 1, and every array's SHA-256 (``--write-reference`` records those in
  ``src/prefekf/data/datasets/reference_builds.json``, the reference build).
* ``oracle``: per task (dataset seed 0, run seed 0), for the run defaults (pool 150,000,
  test 3,000) and the B = 60 sweep sizes (pool 20,000, test 1,000): the oracle's flip rate
  on the test set (ties left out), the share of tie pairs (equal true returns) in pool and
  test, the share of pool segments that straddle a goal switch, the states the pool
  touches (what a scoring pass evaluates), and the test log-likelihood of the oracle's own
  probabilities (the Bayes ceiling: ties contribute log ½).
* ``references``: offline RL's reference returns of each task (D4RL's maze2d normalisation
  with the generator's controllers: uniform random actions and the noise-free planner, 100
  episodes each in the evaluation environment), recomputed: means, standard errors, the
  share of random episodes that never come near the goal, seconds.
* ``main-time``: one run per method, small ``main`` scale (budget 20, pool 3,000, test
  1,000, InfoGain, seed 0), each in its own process, on ``halfcheetah-mixed`` and on
  ``maze2d-umaze``: the ratio of their times says what the mazes add to the preset.

* ``tuning``: PreferenceEKF at B = 60 on the three sparse mazes' **tuning data** (dataset
  seed 1; the reported comparison uses seed 0), pool 20,000, test 1,000, run seeds
  ``--seeds``, InfoGain and random, for the warm-up and filter settings of
  :data:`TUNING_VARIANTS` (each a set of ``method.options``): the test log-likelihood after
  the warm-up and after the last label, and the final accuracy. In this process, one run
  after another (about 15 s a run on 2 cores); ``--results FILE`` continues a file.
  Beside them (key ``fit``), how well the reward MLP fits each maze from many labels: the
  warm-up alone on 100, 500 and 2,000 pairs with 4,000 SGD steps of 16 pairs (run seed 0),
  and on umaze's 2,000 pairs with 20,000 steps, learning rate 1e-2, or a 256-256 network;
  test log-likelihood and accuracy. The reward model's inputs (``task.features``,
  :mod:`prefekf.data.features`) are the observation itself unless a variant names
  ``goal-relative``; the main fits are repeated with ``goal-relative``.

``python benchmarks/bench_maze2d.py`` (``--quick``: 3,000 states, small pools, EKF only;
``tuning`` is not in the default parts).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

import numpy as np

from common import Results, child_main, markdown_table, run_child

TASKS = ("maze2d-umaze", "maze2d-medium", "maze2d-large", "maze2d-umaze-dense", "maze2d-medium-dense", "maze2d-large-dense")
REFERENCE = Path(__file__).resolve().parents[1] / "src" / "prefekf" / "data" / "datasets" / "reference_builds.json"
SIZES = {"defaults": (150_000, 3_000), "b60": (20_000, 1_000)}
METHODS = ("ekf", "ensemble", "dropout", "laplace", "llmcmc")


def part_generate(cache_dir: str | None, num_states: int, seeds: list[int]) -> dict[str, Any]:
    import h5py

    from prefekf.data.datasets import generate_builtin, load_dataset
    from prefekf.data.datasets.d4rl_hdf5 import CHECKSUM_ATTR

    out: dict[str, Any] = {}
    for name in TASKS:
        for seed in seeds:
            t0 = time.perf_counter()
            path = generate_builtin(name, seed=seed, cache_dir=cache_dir, num_states=num_states, force=True)
            seconds = time.perf_counter() - t0
            md = load_dataset(path).metadata
            with h5py.File(path, "r") as f:
                sums = json.loads(f.attrs[CHECKSUM_ATTR])["datasets"]
            out[f"{name}/{seed}"] = {
                "task": name, "seed": seed, "seconds": round(seconds, 2), "mb": round(path.stat().st_size / 2**20, 2),
                "episodes": md["num_trajectories"], "goals_reached": md["goals_reached"],
                "goals_abandoned": md["goals_abandoned"], "goal_steps_median": md["goal_steps_median"],
                "sparse_reward_share": round(md["sparse_reward_share"], 4), "checksums": sums}
            print(f"{name} seed {seed}: {seconds:.1f} s", flush=True)
    return out


def ds_sparse(ds: Any) -> np.ndarray:
    """The sparse reward of every row of a Maze2D dataset (whichever reward it names)."""
    from prefekf.data.datasets.maze_layout import goal_rewards

    return goal_rewards(ds.observations, "sparse")


def _oracle_row(name: str, pool: int, test: int, num_states: int, cache_dir: str | None) -> dict[str, Any]:
    import prefekf
    from prefekf.data.datasets import load_dataset
    from prefekf.data.oracles import segment_true_returns
    from prefekf.data.pairs import touched_states

    ds = load_dataset(name, num_states=num_states, cache_dir=cache_dir)
    task = prefekf.prepare_task(prefekf.RunConfig(dataset=name, pool_size=pool, test_size=test), ds)
    ra, rb = segment_true_returns(ds, task.pool)
    ta, tb = segment_true_returns(ds, task.test)
    import h5py

    with h5py.File(ds.metadata["cache_path"], "r") as f:
        gid = f["infos/goal_id"][()]
    starts = np.concatenate([task.pool.a_start, task.pool.b_start])
    lengths = np.concatenate([task.pool.a_len, task.pool.b_len])
    straddle = gid[starts] != gid[starts + lengths - 1]
    sparse = np.concatenate([[0.0], np.cumsum(ds_sparse(ds), dtype=np.float64)])
    arrives = (sparse[starts + lengths] - sparse[starts]) > 0  # segments with a sparse return
    from prefekf.data.oracles import make_annotator

    p = np.clip(make_annotator(ds, task.pool).oracle.probs(ta, tb), 1e-6, 1 - 1e-6)
    y = task.test_y
    ceiling = float(np.mean(y * np.log(p) + (1 - y) * np.log(1 - p)))
    unique = touched_states(ds.num_states, [task.pool], ds.starts)[0].size
    return {"task": name, "pool": task.pool.size, "test": task.test.size, "flip_rate": round(task.flip_rate, 4),
            "pool_ties": round(float(np.mean(ra == rb)), 4), "test_ties": round(float(np.mean(ta == tb)), 4),
            "zero_zero_test": round(float(np.mean((ta == 0) & (tb == 0))), 4), "straddle": round(float(straddle.mean()), 4),
            "sparse_segments": round(float(arrives.mean()), 4),
            "straddle_of_sparse": round(float(straddle[arrives].mean()), 4) if arrives.any() else None,
            "touched_states": int(unique), "ceiling_loglik": round(ceiling, 4)}


def part_oracle(cache_dir: str | None, num_states: int, quick: bool) -> dict[str, Any]:
    sizes = {"quick": (2_000, 500)} if quick else SIZES
    return {f"{label}/{name}": {"sizes": label, **_oracle_row(name, pool, test, num_states, cache_dir)}
            for label, (pool, test) in sizes.items() for name in TASKS}


def part_references(cache_dir: str | None, num_states: int, quick: bool) -> dict[str, Any]:
    from prefekf.data.datasets import generate_builtin
    from prefekf.offline_rl.reference_scores import reference_scores, sidecar_path

    out: dict[str, Any] = {}
    for name in TASKS[:1] if quick else TASKS:
        path = generate_builtin(name, cache_dir=cache_dir, num_states=num_states)
        sidecar_path(path).unlink(missing_ok=True)
        t0 = time.perf_counter()
        refs = reference_scores(path, num_episodes=5 if quick else None)
        side = json.loads(Path(refs.source).read_text())
        rr, bb = np.asarray(side["random_returns"]), np.asarray(side["best_returns"])
        out[name] = {"task": name, "episodes": side["num_episodes"], "r_random": refs.r_random, "r_best": refs.r_best,
                     "random_se": float(rr.std(ddof=1) / np.sqrt(rr.size)), "best_se": float(bb.std(ddof=1) / np.sqrt(bb.size)),
                     "random_zero": float(np.mean(rr == 0)), "seconds": round(time.perf_counter() - t0, 1)}
        print(f"{name}: R_random {refs.r_random:.1f}, R_best {refs.r_best:.1f}", flush=True)
    return out


def _child_run(args: dict[str, Any]) -> dict[str, Any]:
    import prefekf

    t0 = time.perf_counter()
    res = prefekf.run(prefekf.RunConfig(**args))
    return {"total_s": round(time.perf_counter() - t0, 2), "compile_s": res.summary["timing"].get("compile_s"),
            "final_loglik": res.final["test_loglik"], "epic": res.summary["reward_quality"]["epic"]}


def part_main_time(quick: bool) -> dict[str, Any]:
    base = dict(budget=20, pool_size=3000, test_size=1000, acquisition="infogain", seed=0)
    out: dict[str, Any] = {}
    for method in METHODS[:1] if quick else METHODS:
        for task in ("halfcheetah-mixed", "maze2d-umaze"):
            extra = {"num_samples": 5} if method == "ensemble" else {}
            out[f"{method}/{task}"] = {"method": method, "task": task,
                                       **run_child(__file__, "run", {**base, "dataset": task, "method": method, **extra})}
            print(f"{method} on {task}: {out[f'{method}/{task}']['total_s']} s", flush=True)
    return out


#: ``--part tuning``: name → the EKF's ``method.options`` (sgd.learning_rate is 3e-3 by
#: default, obs_noise fixed, prior_var_mode fixed), and ``features`` the reward model's inputs.
TUNING_VARIANTS: dict[str, dict[str, Any]] = {
    "default": {},
    "lr1e-4": {"sgd.learning_rate": 1e-4},
    "lr3e-4": {"sgd.learning_rate": 3e-4},
    "steps100": {"sgd.num_steps": 100},
    "evidence": {"prior_var_mode": "evidence"},
    "moment": {"obs_noise": "moment"},
    "lr3e-4+moment": {"sgd.learning_rate": 3e-4, "obs_noise": "moment"},
    "lr1e-4+moment": {"sgd.learning_rate": 1e-4, "obs_noise": "moment"},
    # the goal-relative reward-model inputs (prefekf.data.features); the variants above
    # use the observation itself, as every run did before the features existed
    "goal-relative": {"features": "goal-relative"},
    "goal-relative+moment": {"features": "goal-relative", "obs_noise": "moment"},
    "goal-relative+lr3e-4+moment": {"features": "goal-relative", "sgd.learning_rate": 3e-4, "obs_noise": "moment"},
    "goal-relative+lr1e-3+moment": {"features": "goal-relative", "sgd.learning_rate": 1e-3, "obs_noise": "moment"},
}
_TUNING_RANDOM = ("default", "lr1e-4", "lr3e-4", "lr3e-4+moment", "goal-relative", "goal-relative+moment",
                  "goal-relative+lr3e-4+moment", "goal-relative+lr1e-3+moment")
#: Settings of every ``tuning`` and ``fit`` run: the tuning data at the B = 60 sizes.
_TUNING_BASE = dict(dataset_seed=1, pool_size=20_000, test_size=1000, compile_cache=True)


def part_tuning(rows: dict[str, Any], seeds: list[int], save: Any) -> dict[str, Any]:
    import prefekf

    for name, options in TUNING_VARIANTS.items():
        for acquisition in ("infogain", "random") if name in _TUNING_RANDOM else ("infogain",):
            for task in TASKS[:3]:
                for seed in seeds:
                    key = f"{task}/{name}/{acquisition}/s{seed}"
                    if key in rows:
                        continue
                    t0 = time.perf_counter()
                    opts = dict(options)
                    features = opts.pop("features", "observation")
                    cfg = prefekf.RunConfig(dataset=task, seed=seed, budget=60, acquisition=acquisition, features=features,
                                            option_defaults="paper", **_TUNING_BASE, **{f"method.options.{k}": v for k, v in opts.items()})
                    res = prefekf.run(cfg)
                    rows[key] = {"task": task, "variant": name, "acquisition": acquisition, "seed": seed,
                                 "warmup_loglik": res.rows[0]["test_loglik"], "final_loglik": res.rows[-1]["test_loglik"],
                                 "final_acc": res.rows[-1]["test_acc"], "seconds": round(time.perf_counter() - t0, 1)}
                    save()
                    print(key, rows[key]["warmup_loglik"], rows[key]["final_loglik"], flush=True)
    return rows


def part_fit(rows: dict[str, Any], save: Any) -> dict[str, Any]:
    """The reward MLP fitted to many labelled pairs (module docstring, ``tuning``)."""
    import prefekf

    plain = ((64, 64), 4000, 3e-3)
    fits = [(task, warmup, *plain, features) for features in ("observation", "goal-relative") for task in TASKS[:3]
            for warmup in (100, 500, 2000)]
    # on umaze with 2,000 pairs: longer, faster, wider
    fits += [(TASKS[0], 2000, (64, 64), 20_000, 3e-3, "observation"), (TASKS[0], 2000, (256, 256), 4000, 3e-3, "observation"),
             (TASKS[0], 2000, (64, 64), 4000, 1e-2, "observation")]
    for task, warmup, hidden, steps, lr, features in fits:
        key = (f"{task}/w{warmup}" + ("" if (hidden, steps, lr) == plain else f"/h{hidden[0]}/n{steps}/lr{lr:g}")
               + ("" if features == "observation" else f"/{features}"))
        if key in rows:
            continue
        t0 = time.perf_counter()
        cfg = prefekf.RunConfig(dataset=task, seed=0, budget=1, warmup=warmup, acquisition="random", hidden=hidden,
                                features=features, **_TUNING_BASE,
                                **{"method.options.sgd.num_steps": steps, "method.options.sgd.batch_size": 16,
                                   "method.options.sgd.learning_rate": lr})
        res = prefekf.run(cfg)
        rows[key] = {"task": task, "warmup": warmup, "hidden": list(hidden), "sgd_steps": steps, "sgd_lr": lr, "features": features,
                     "test_loglik": res.rows[0]["test_loglik"], "test_acc": res.rows[0]["test_acc"],
                     "seconds": round(time.perf_counter() - t0, 1)}
        save()
        print(key, rows[key]["test_loglik"], flush=True)
    return rows


def _tuning_table(rows: dict[str, Any]) -> str:
    by: dict[tuple[str, str], dict[str, list[dict[str, Any]]]] = {}
    for r in rows.values():
        by.setdefault((r["variant"], r["acquisition"]), {}).setdefault(r["task"], []).append(r)
    out = []
    for (variant, acq), tasks in by.items():
        row: dict[str, Any] = {"variant": variant, "acq": acq}
        for task, rs in tasks.items():
            short = task.split("-")[1]
            row[short] = (f"{np.mean([r['warmup_loglik'] for r in rs]):.3f} → {np.mean([r['final_loglik'] for r in rs]):.3f}"
                          f" (n={len(rs)})")
        row["mean"] = np.mean([np.mean([r["final_loglik"] for r in rs]) for rs in tasks.values()])
        out.append(row)
    return markdown_table(out, [("variant", "variant", "s"), ("queries", "acq", "s"), ("umaze", "umaze", "s"),
                                ("medium", "medium", "s"), ("large", "large", "s"), ("mean final", "mean", ".3f")])


def write_reference(generated: dict[str, Any]) -> None:
    """Record the generated hashes as the reference build of the Maze2D tasks."""
    import gymnasium_robotics
    import mujoco

    from common import cpu_model

    ref = json.loads(REFERENCE.read_text())
    for row in generated.values():
        ref["tasks"].setdefault(row["task"], {})[str(row["seed"])] = row["checksums"]
    ref["built_with_maze2d"] = {"cpu": cpu_model(), "date": time.strftime("%Y-%m-%d"), "mujoco": mujoco.__version__,
                                "gymnasium_robotics": gymnasium_robotics.__version__, "numpy": np.__version__}
    REFERENCE.write_text(json.dumps(ref, indent=1, sort_keys=True) + "\n")


def _print(results: dict[str, Any]) -> None:
    if "generate" in results:
        print(markdown_table(results["generate"].values(), [
            ("task", "task", "s"), ("seed", "seed", "d"), ("s", "seconds", ".1f"), ("MB", "mb", ".2f"),
            ("episodes", "episodes", "d"), ("goals", "goals_reached", "d"), ("abandoned", "goals_abandoned", "d"),
            ("steps/goal (median)", "goal_steps_median", ".0f"), ("sparse share", "sparse_reward_share", ".3f")]))
    if "oracle" in results:
        print(markdown_table(results["oracle"].values(), [
            ("sizes", "sizes", "s"), ("task", "task", "s"), ("flip rate", "flip_rate", ".3f"), ("pool ties", "pool_ties", ".3f"),
            ("test ties", "test_ties", ".3f"), ("straddle", "straddle", ".3f"), ("with sparse return", "sparse_segments", ".3f"),
            ("of those straddling", "straddle_of_sparse", ".3f"), ("states touched", "touched_states", "d"),
            ("ceiling LL", "ceiling_loglik", ".3f")]))
    if "references" in results:
        print(markdown_table(results["references"].values(), [
            ("task", "task", "s"), ("episodes", "episodes", "d"), ("R_random", "r_random", ".1f"), ("± se", "random_se", ".1f"),
            ("random at 0", "random_zero", ".2f"), ("R_best", "r_best", ".1f"), ("± se", "best_se", ".1f"), ("s", "seconds", ".1f")]))
    if "main-time" in results:
        print(markdown_table(results["main-time"].values(), [
            ("method", "method", "s"), ("task", "task", "s"), ("total s", "total_s", ".1f"), ("final LL", "final_loglik", ".3f"),
            ("EPIC", "epic", ".3f")]))
    if "tuning" in results:
        print(_tuning_table(results["tuning"]))
    if "fit" in results:
        fits = [{"features": "observation", **r, "net": "-".join(map(str, r.get("hidden", [64, 64])))}
                for r in results["fit"].values()]
        print(markdown_table(fits, [("task", "task", "s"), ("features", "features", "s"), ("warm-up pairs", "warmup", "d"),
                                    ("hidden", "net", "s"),
                                                      ("SGD steps", "sgd_steps", "d"), ("lr", "sgd_lr", "g"),
                                                      ("test LL", "test_loglik", ".3f"), ("accuracy", "test_acc", ".3f")]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--part", action="append", choices=["generate", "oracle", "references", "main-time", "tuning"])
    ap.add_argument("--results", type=Path, help="continue this results file (the tuning part skips the runs it holds)")
    ap.add_argument("--cache-dir", default=None, help="dataset cache (default prefekf's)")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    ap.add_argument("--write-reference", action="store_true", help="record the generated hashes as the reference build")
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--child", nargs=2)
    a = ap.parse_args()
    if child_main(a.child, {"run": _child_run}):
        return
    num_states = 3_000 if a.quick else 50_000
    res = Results("maze2d", quick=a.quick, path=a.results, resume=True)
    for part in a.part or ["generate", "oracle", "references", "main-time"]:
        t0 = time.perf_counter()
        if part == "generate":
            res.data["generate"] = part_generate(a.cache_dir, num_states, a.seeds)
            if a.write_reference and not a.quick:
                write_reference(res.data["generate"])
        elif part == "oracle":
            res.data["oracle"] = part_oracle(a.cache_dir, num_states, a.quick)
        elif part == "references":
            res.data["references"] = part_references(a.cache_dir, num_states, a.quick)
        elif part == "tuning":
            res.data["tuning"] = part_tuning(res.data.setdefault("tuning", {}), a.seeds, res.save)
            res.data["fit"] = part_fit(res.data.setdefault("fit", {}), res.save)
        else:
            res.data["main-time"] = part_main_time(a.quick)
        print(f"[{part}: {time.perf_counter() - t0:.0f} s]", flush=True)
        res.save()
    _print(res.data)
    print(f"\nwritten {res.save()}")


if __name__ == "__main__":
    main()
