"""Speed benchmark: exact vs amortised scoring and float32 vs bfloat16 on this CPU.

    python benchmarks/bench_speed.py                    # every part
    python benchmarks/bench_speed.py --part paired      # one part: default, paired, quality, ratios, soar, kernel
    python benchmarks/bench_speed.py --quick            # small sizes, to check the script

Parts (each measured run in its own process, so compile caches and memory do not leak):

- ``default``: the README's ``prefekf run`` command as a user runs it (process start,
  imports, compilation, dataset cached), wall time with a cold and a warm compilation cache.
- ``paired``: the default task at paper defaults, seeds 0–4, scoring exact/float32 (the
  paper), amortised/float32, amortised/auto-precision, exact/auto: final test
  log-likelihood and normalised AUC paired by seed, total time, scoring passes.
- ``quality``: the queries amortised scoring asks, ranked among the pool by InfoGain
  under fresh draws (exact scoring's ranking) at every step.
- ``ratios``: PreferenceEKF (the defaults, which re-fit the subspace every 20 labels;
  ``--option-defaults paper``, the paper's fixed subspace; ``--option-defaults refit``,
  a warm re-fit every 10 labels; ``--selection argmax``, the paper's rule) vs DeepEnsemble
  vs Dropout, back to back.
- ``soar``: the authors' SOAR configuration (eggplant, held-out trajectories, test 1,020
  pairs, every remaining pair in the pool, B = 60).
- ``kernel``: 2048³ GEMM rates (float32, bfloat16 → float32) and the scoring pass's share
  of each, in the same process.

Prints tables; writes benchmarks/results/speed-<date>.json. Uses ``common.py`` beside it
(a sibling import).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from common import Results, best_of, child_main, gemm_gflops, run_child

HERE = Path(__file__).resolve().parent
SOAR = os.environ.get("PREFEKF_SOAR_ROOT", str(HERE.parents[1] / "shared" / "data" / "soar"))
EGGPLANT = f"{SOAR}/scene_02_eggplant_wooden_bowl/put_the_purple_eggplant_in_the_brown_bowl"
VARIANTS = {"exact/float32": dict(scoring="exact", precision="float32"),
            "amortised/float32": dict(scoring="amortised", precision="float32"),
            "amortised/auto": dict(scoring="amortised", precision="auto"),
            "exact/auto": dict(scoring="exact", precision="auto"),
            # a quarter of the draws refreshed per label instead of the default tenth
            "amortised-r4/auto": dict(scoring="amortised", precision="auto", refresh_groups=4)}


def _child_run(args: dict) -> dict:
    import resource

    import numpy as np

    import prefekf
    from prefekf.maths.evaluation.stats import normalized_auc

    res = prefekf.run(prefekf.RunConfig(**args["config"]))
    t = res.summary["timing"]
    ll = res.metric("test_loglik")
    return {"final_loglik": float(ll[-1]), "warmup_loglik": float(ll[0]), "auc": float(normalized_auc(ll)), "total_s": t["total_s"],
            "compile_s": float(sum(t["compile_s"].values())), "acquire_s": t["total_acquire_s"], "update_s": t["total_update_s"],
            "passes": t["scoring_passes"], "scoring": t["scoring"], "asked": res.summary["asked"],
            "min_ess": float(np.min(res.metric("scoring_ess"))), "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}


def _child_quality(args: dict) -> dict:
    """Drive the amortised steps by hand; at each step rank the chosen query by InfoGain
    under M fresh draws from the same belief (what exact scoring would see)."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    import prefekf
    from prefekf.maths.scoring.acquisition import infogain
    from prefekf.learning.loop import pass_keys, step_keys
    from prefekf.data.pair_scoring import build_pair_index, make_pair_prob_fn

    cfg = prefekf.RunConfig(**args["config"])
    task = prefekf.prepare_task(cfg)
    model, method = prefekf.build_method(cfg, task.dataset.obs_dim, task.max_len)
    steps = prefekf.make_steps(cfg, task, model, method)
    k_init, keys = step_keys(cfg)
    compiled, _, _ = prefekf.compile_steps(steps, k_init, task.warmup_pairs(), task.pool_pair(0), task.pool.size)
    pool_fn = make_pair_prob_fn(model, build_pair_index(task.states, task.pool, task.dataset.starts), beta=1.0 / task.max_len,
                                precision=cfg.runtime.precision)
    fresh = jax.jit(lambda key, belief: infogain(key, pool_fn(method.sample(key, belief, method.num_samples))))
    belief = compiled.init(k_init, task.warmup_pairs())
    asked = jnp.zeros(task.pool.size, bool)
    cache, pct = None, []
    for t in range(cfg.budget):
        ks, kc = pass_keys(keys, t)
        if cache is None:
            idx, _, _, cache, _ = compiled.scoring_start(ks, kc, belief, asked)
        else:
            idx, _, _, cache, _ = compiled.scoring_step(ks, kc, belief, asked, cache)
        exact = np.asarray(fresh(jax.random.fold_in(ks, 7), belief))
        open_ = ~np.asarray(asked)
        pct.append(float(np.mean(exact[open_] <= exact[int(idx)])))  # 1.0 = exact scoring's best
        asked = asked.at[int(idx)].set(True)
        belief, _ = compiled.update(keys[t + 1, 2], belief, task.pool_pair(int(idx)))
    return {"percentile_median": float(np.median(pct)), "percentile_mean": float(np.mean(pct)), "percentile_min": float(np.min(pct)),
            "top1pct_share": float(np.mean(np.asarray(pct) >= 0.99))}


def _child_kernel(args: dict) -> dict:
    import jax

    import prefekf
    from prefekf.maths.scoring.state_rewards import cpu_has_bf16_matmul
    from prefekf.data.pair_scoring import build_pair_index, make_pair_prob_fn
    from prefekf.data.pairs import QuerySet

    gemm = {p: gemm_gflops(p) for p in ("float32", "bfloat16")}
    cfg = prefekf.RunConfig(**args["config"])
    task = prefekf.prepare_task(cfg)
    model, _ = prefekf.build_method(cfg, task.dataset.obs_dim, task.max_len)
    index = build_pair_index(task.states, QuerySet.concatenate([task.pool, task.test]), task.dataset.starts)
    thetas = jax.vmap(model.init)(jax.random.split(jax.random.key(1), 100))
    flops = 2 * (model.num_params - sum(b[3] for b in model.layer_slices)) * index.states.shape[0] * 100
    out = {"gemm_gflops": gemm, "states": int(index.states.shape[0]), "pairs": int(index.a_first.shape[0]), "useful_gflop": flops / 1e9}
    for precision in ("float32", "bfloat16"):
        s = best_of(jax.jit(make_pair_prob_fn(model, index, beta=0.02, precision=precision)), thetas)
        out[precision] = {"pass_s": s, "gflops": flops / s / 1e9, "share_f32_gemm": flops / s / 1e9 / gemm["float32"],
                          "share_bf16_gemm": flops / s / 1e9 / gemm["bfloat16"]}
    out["cpu_has_bf16"] = cpu_has_bf16_matmul()
    return out


def _spawn(kind: str, args: dict, env: dict | None = None) -> dict:
    # measured runs compile from scratch: a warm cache would favour whichever variant ran later
    return run_child(__file__, kind, {**args, "config": {"compile_cache": False, **args.get("config", {})}}, env)


def part_default(quick: bool) -> dict:
    """The README command, timed from outside, cold and warm compilation cache (and warm
    with the paper's fixed subspace, ``--option-defaults paper``)."""
    extra = ["--budget", "10", "--pool-size", "5000", "--test-size", "500"] if quick else []
    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        env = dict(os.environ)
        cache = Path(tmp) / "jax"
        for i, (label, flags) in enumerate((("cold", []), ("warm", []), ("warm, --option-defaults paper", ["--option-defaults", "paper"]))):
            t0 = time.perf_counter()
            r = subprocess.run([sys.executable, "-m", "prefekf.cli", "run", "--quiet", *extra, *flags, "--out", f"{tmp}/run{i}"],
                               env={**env, "JAX_COMPILATION_CACHE_DIR": str(cache)}, capture_output=True, text=True)
            wall = time.perf_counter() - t0
            if r.returncode != 0:
                raise RuntimeError(r.stderr[-2000:])
            summary = json.loads((Path(tmp) / f"run{i}" / "summary.json").read_text())
            out[label] = {"wall_s": wall, "total_s": summary["timing"]["total_s"], "compile_s": sum(summary["timing"]["compile_s"].values()),
                          "final_loglik": summary["final"]["test_loglik"], "scoring": summary["timing"]["scoring"]}
    return out


#: the scoring comparisons (paired, quality, soar) keep the paper's fixed subspace they were measured with
PAPER_OPTIONS = {"option_defaults": "paper"}


def part_paired(quick: bool, seeds: list[int], variants: list[str]) -> dict:
    base = {**(dict(budget=10, pool_size=5000, test_size=500) if quick else {}), **PAPER_OPTIONS}
    out: dict = {v: [] for v in variants}
    for seed in seeds:
        for v in variants:
            out[v].append({"seed": seed, **_spawn("run", {"config": {**base, **VARIANTS[v], "seed": seed}})})
    return out


def part_quality(quick: bool, seeds: list[int], variants: list[str]) -> dict:
    base = {**(dict(budget=10, pool_size=5000, test_size=500) if quick else {}), **PAPER_OPTIONS}
    return {v: [_spawn("quality", {"config": {**base, **VARIANTS[v], "seed": s}}) for s in seeds]
            for v in variants if VARIANTS[v]["scoring"] == "amortised"}


def part_ratios(quick: bool, scoring: dict) -> dict:
    base = dict(budget=10, pool_size=5000, test_size=500) if quick else {}
    out = {m: _spawn("run", {"config": {**base, **scoring, "method": m}}) for m in ("ekf", "ensemble", "dropout")}
    out["ekf (paper's fixed subspace)"] = _spawn("run", {"config": {**base, **scoring, "method": "ekf", **PAPER_OPTIONS}})
    out["ekf (refit)"] = _spawn("run", {"config": {**base, **scoring, "method": "ekf", "option_defaults": "refit"}})
    out["ekf (argmax)"] = _spawn("run", {"config": {**base, **scoring, "method": "ekf", "selection": "argmax"}})  # the paper's rule
    return out


def part_soar(quick: bool, seeds: list[int], variants: list[str]) -> dict:
    if not Path(EGGPLANT).is_dir():
        return {"skipped": f"{EGGPLANT} not found"}
    base = dict(dataset=EGGPLANT, test_split="trajectories", test_size=1020, budget=10 if quick else 60, **PAPER_OPTIONS)
    return {v: [{"seed": s, **_spawn("run", {"config": {**base, **VARIANTS[v], "seed": s}})} for s in seeds] for v in variants}


def _mean(rows, key):
    vals = [r[key] for r in rows]
    return sum(vals) / len(vals)


def _print(results: dict) -> None:
    m = results["machine"]
    print(f"\nprefekf speed benchmark — {m['date']} — {m['cpu']} × {m['cpu_count']} cores")
    if "default" in results:
        for k, v in results["default"].items():
            print(f"README command, {k} compile cache: wall {v['wall_s']:.1f} s (run {v['total_s']:.1f} s, compile {v['compile_s']:.1f} s), "
                  f"final LL {v['final_loglik']:.4f}, scoring {v['scoring']}")
    for part in ("paired", "soar"):
        if part not in results or "skipped" in results[part]:
            continue
        print(f"\n{part}: variant | seeds | final LL per seed | mean final LL | mean AUC | mean total s | passes | min ESS")
        ref = results[part].get("exact/float32")
        for v, rows in results[part].items():
            diff = ""
            if ref and v != "exact/float32":
                d = [a["final_loglik"] - b["final_loglik"] for a, b in zip(rows, ref)]
                diff = f" | Δ vs exact/f32 paired: mean {sum(d) / len(d):+.4f}, min {min(d):+.4f}, max {max(d):+.4f}"
            per_seed = ", ".join(f"{r['final_loglik']:.3f}" for r in rows)
            print(f"{v} | {len(rows)} | {per_seed} | {_mean(rows, 'final_loglik'):.4f} | "
                  f"{_mean(rows, 'auc'):.4f} | {_mean(rows, 'total_s'):.1f} | {_mean(rows, 'passes'):.1f} | {_mean(rows, 'min_ess'):.1f}{diff}")
    if "quality" in results:
        for v, rows in results["quality"].items():
            print(f"quality {v}: chosen query's percentile under exact InfoGain, median {_mean(rows, 'percentile_median'):.4f}, "
                  f"mean {_mean(rows, 'percentile_mean'):.4f}, worst {min(r['percentile_min'] for r in rows):.3f}, "
                  f"top-1 % share {_mean(rows, 'top1pct_share'):.2f}")
    if "ratios" in results:
        ekf = results["ratios"]["ekf"]["total_s"]
        for m, r in results["ratios"].items():
            print(f"ratio {m}: total {r['total_s']:.1f} s = {r['total_s'] / ekf:.2f} × EKF (final LL {r['final_loglik']:.3f})")
    if "kernel" in results:
        k = results["kernel"]
        print(f"\nGEMM 2048³: float32 {k['gemm_gflops']['float32']:.0f} GFLOP/s, bfloat16→float32 {k['gemm_gflops']['bfloat16']:.0f} GFLOP/s "
              f"(CPU bf16 matrix units: {k['cpu_has_bf16']}); pass over {k['states']} states, {k['pairs']} pairs, M = 100, "
              f"{k['useful_gflop']:.1f} GFLOP")
        for p in ("float32", "bfloat16"):
            v = k[p]
            print(f"  {p}: {v['pass_s']:.3f} s = {v['gflops']:.0f} GFLOP/s = {100 * v['share_f32_gemm']:.0f} % of the f32 GEMM, "
                  f"{100 * v['share_bf16_gemm']:.0f} % of the bf16 GEMM")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--part", action="append", choices=["default", "paired", "quality", "ratios", "soar", "kernel"])
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--variants", default=",".join(VARIANTS))
    ap.add_argument("--ratio-scoring", default="amortised/auto", choices=list(VARIANTS))
    ap.add_argument("--child", nargs=2)
    a = ap.parse_args()
    if child_main(a.child, {"run": _child_run, "quality": _child_quality, "kernel": _child_kernel}):
        return
    parts = a.part or ["kernel", "default", "paired", "quality", "ratios", "soar"]
    seeds = list(range(2 if a.quick else a.seeds))
    variants = a.variants.split(",")
    subprocess.run([sys.executable, "-m", "prefekf.cli", "datasets", "halfcheetah-mixed"], check=True, capture_output=True)
    res = Results("speed", quick=a.quick)
    results = res.data
    for part in parts:
        t0 = time.perf_counter()
        if part == "default":
            results["default"] = part_default(a.quick)
        elif part == "paired":
            results["paired"] = part_paired(a.quick, seeds, variants)
        elif part == "quality":
            results["quality"] = part_quality(a.quick, seeds[:2], variants)
        elif part == "ratios":
            results["ratios"] = part_ratios(a.quick, VARIANTS[a.ratio_scoring])
        elif part == "soar":
            results["soar"] = part_soar(a.quick, seeds[:3], variants)
        elif part == "kernel":
            results["kernel"] = _spawn("kernel", {"config": dict(budget=10, pool_size=5000, test_size=500) if a.quick else {}})
        print(f"[{part}: {time.perf_counter() - t0:.0f} s]", flush=True)
        res.save()  # after every part: a killed benchmark keeps what it measured
    _print(results)
    print(f"\nwritten {res.save()}")


if __name__ == "__main__":
    main()
