"""Scoring benchmark: reward-kernel layouts and precisions, bf16's effect on the chosen
query, and how fast importance weights of reused posterior draws degrade.

    python benchmarks/bench_scoring.py                  # all parts, default task, paper defaults
    python benchmarks/bench_scoring.py --part kernel    # kernel table + GEMM rates only
    python benchmarks/bench_scoring.py --part bf16      # bf16 vs float32: arg-max query, probabilities
    python benchmarks/bench_scoring.py --part ess       # ESS of reused draws over labels
    python benchmarks/bench_scoring.py --quick          # small sizes, to check the script

Task: ``halfcheetah-mixed`` (the default built-in task), pool 150,000 + test 3,000 pairs
on one shared state index (as the active loop scores them), M = 100 models of the
17→64→64→1 reward MLP. Timings: wall and process-CPU seconds per call, best of
``--rounds`` rounds that interleave every variant (the machine is shared, so the best of
interleaved rounds is the least-disturbed view), with the 2048³ float32 and bfloat16 GEMM
rates of the same rounds. Useful FLOPs = 2·(17·64 + 64·64 + 64)·S·M. The reference
layout of each table (``reference: …``) is a vmap over groups of 10 models through
``prefekf.data.pair_scoring.state_rewards``, the layout the kernels of ``prefekf.maths.scoring.state_rewards``
are measured against. Writes ``benchmarks/results/scoring-<date>.json``. Uses
``common.py`` beside it (a sibling import).
"""

from __future__ import annotations

import argparse
import time

from common import Results, gemm_program


def _task(quick: bool):
    import prefekf
    from prefekf.data.pair_scoring import build_pair_index
    from prefekf.data.pairs import QuerySet

    cfg = prefekf.RunConfig(pool_size=5000, test_size=500, budget=10) if quick else prefekf.RunConfig()
    task = prefekf.prepare_task(cfg)
    model, method = prefekf.build_method(cfg, task.dataset.obs_dim, task.max_len)
    idx = build_pair_index(task.states, QuerySet.concatenate([task.pool, task.test]), task.dataset.starts)
    return cfg, task, model, method, idx


def _timer(fn, *args):
    import jax

    jax.block_until_ready(fn(*args))

    def once():
        w0, c0 = time.perf_counter(), time.process_time()
        jax.block_until_ready(fn(*args))
        return time.perf_counter() - w0, time.process_time() - c0

    return once


def _interleaved(timers: dict, rounds: int) -> dict:
    best = {k: [float("inf"), float("inf")] for k in timers}
    for _ in range(rounds):
        for k, once in timers.items():
            w, c = once()
            best[k] = [min(best[k][0], w), min(best[k][1], c)]
    return best


def _unflatten(model, theta):
    """(W ``[in, out]``, b ``[out]``) per layer of one flat θ ``[P]`` (``model.layer_slices``)."""
    return [(theta[w:b].reshape(i, o), theta[b : b + o]) for w, b, i, o in model.layer_slices]


def _explored(model, states, kind: str, group: int, dtype):
    """Layouts measured and rejected (kept here for the record, not in the library):

    - ``stacked``: the first layer of ``group`` models as one wider product,
      x [W_1^(1) … W_1^(G)] ``[C, G·H]``, then per model its column slice;
    - ``blockdiag``: all layers of ``group`` models as one chain of products, the later
      ones block-diagonal ``[G·H, G·H]`` (G× the FLOPs, G× fewer calls);
    - ``allbf16``: the rows kernel with the first layer in bfloat16 too."""
    import jax
    import jax.numpy as jnp

    x = states.astype(dtype)

    def grp(tg):
        ls = [_unflatten(model, tg[i]) for i in range(group)]
        w1 = jnp.concatenate([l[0][0] for l in ls], axis=1).astype(dtype)
        b1 = jnp.concatenate([l[0][1] for l in ls])
        h = jnp.dot(x, w1, preferred_element_type=jnp.float32) + b1
        if kind == "stacked":
            width = model.hidden[0]
            out = []
            for i, l in enumerate(ls):
                (w2, b2), (w3, b3) = l[1], l[2]
                a = jax.nn.relu(h[:, i * width : (i + 1) * width]).astype(dtype)
                h2 = jax.nn.relu(jnp.dot(a, w2.astype(dtype), preferred_element_type=jnp.float32) + b2)
                out.append(jnp.sum(h2 * w3[:, 0], axis=-1) + b3[0])
            return jnp.stack(out)
        for layer in (1, 2):
            h = jax.nn.relu(h).astype(dtype)
            w = jax.scipy.linalg.block_diag(*[l[layer][0] for l in ls]).astype(dtype)
            h = jnp.dot(h, w, preferred_element_type=jnp.float32) + jnp.concatenate([l[layer][1] for l in ls])
        return h.T

    def f(thetas):
        m = thetas.shape[0]
        return jax.lax.map(grp, thetas.reshape(m // group, group, -1)).reshape(m, -1)

    return f


def _blocked(fn_of_block, states, c):
    """Apply ``fn_of_block(xb [C, D]) -> [G, C]`` over state blocks: ``[G, S]``."""
    import jax
    import jax.numpy as jnp

    s = states.shape[0]
    blocks = states.reshape(s // c, c, -1)
    return lambda th: jnp.moveaxis(jax.lax.map(lambda xb: fn_of_block(xb)(th), blocks), 0, 1).reshape(th.shape[0], -1)


def _allbf16(model, states, c):
    """Rows kernel with every product in bfloat16 (first layer too)."""
    import jax
    import jax.numpy as jnp

    bf = jnp.bfloat16
    blocks = states.astype(bf).reshape(states.shape[0] // c, c, -1)

    def one(t):
        (w1, b1), (w2, b2), (w3, b3) = _unflatten(model, t)

        def blk(x):
            h = jax.nn.relu(jnp.dot(x, w1.astype(bf), preferred_element_type=jnp.float32) + b1).astype(bf)
            h = jax.nn.relu(jnp.dot(h, w2.astype(bf), preferred_element_type=jnp.float32) + b2)
            return jnp.sum(h * w3[:, 0], axis=-1) + b3[0]

        return jax.lax.map(blk, blocks).reshape(-1)

    return lambda th: jax.lax.map(one, th)


def part_kernel(args, task_bits) -> dict:
    import jax
    import jax.numpy as jnp
    import numpy as np

    from prefekf.data import pair_scoring as predictive
    from prefekf.maths.scoring import state_rewards as kernels

    _, _, model, _, idx = task_bits
    m = args.num_samples
    s = idx.states.shape[0]
    sizes = model.layer_sizes
    flops = 2 * sum(i * o for i, o in zip(sizes[:-1], sizes[1:])) * s * m
    thetas = jax.vmap(model.init)(jax.random.split(jax.random.key(0), m))
    thetas = thetas + 0.05 * jax.random.normal(jax.random.key(1), thetas.shape)  # nonzero biases

    def padded(chunk):
        c, n = kernels.plan_blocks(s, chunk)
        return jnp.asarray(np.pad(idx.states, ((0, n - s), (0, 0)), mode="edge")), c

    def reference(chunk):  # vmap over groups of 10 models, states padded to the chunk
        c = min(chunk, s)
        x = jnp.asarray(np.pad(idx.states, ((0, (-s) % c), (0, 0)), mode="edge"))
        return lambda th: jax.lax.map(lambda t: predictive.state_rewards(model, t, x, c), th.reshape(m // 10, 10, -1)).reshape(m, -1)[:, :s]

    def kern(chunk, precision, layout="rows", group=1):
        x, c = padded(chunk)
        return lambda th: kernels.state_rewards(model, th, x, c, precision=precision, layout=layout, group=group)[:, :s]

    def explored(kind, group, dtype, chunk=3104):
        x, c = padded(chunk)
        if kind == "allbf16":
            f = _allbf16(model, x, c)
        else:
            f = _blocked(lambda xb: _explored(model, xb, kind, group, dtype), x, c)
        return lambda th: f(th)[:, :s]

    ynn = {"xla_cpu_experimental_ynn_fusion_type": "LIBRARY_FUSION_TYPE_DOT,LIBRARY_FUSION_TYPE_ELTWISE"}
    variants = {"reference: vmap groups of 10, C=4096, f32 (predictive.state_rewards)": (reference(4096), {})}
    chunks = (4096,) if args.quick else (1552, 3104, 4096, 6208, 12416, s)
    for prec in ("float32", "bfloat16"):
        dt = jnp.float32 if prec == "float32" else jnp.bfloat16
        for c in chunks:
            variants[f"rows C≈{c if c < s else 'all'} {prec}"] = (kern(c, prec), {})
        variants[f"cols C≈3104 {prec}"] = (kern(3104, prec, "cols"), {})
        variants[f"cols C=all {prec}"] = (kern(s, prec, "cols"), {})
        variants[f"rows C≈3104 2 chains/step {prec}"] = (kern(3104, prec, group=2), {})
        variants[f"rows C≈3104 {prec} +ynn eltwise option"] = (kern(3104, prec), ynn)
        for kind, g in (("stacked", 4), ("blockdiag", 2), ("blockdiag", 4)):
            variants[f"[explored] {kind} G={g} C≈3104 {prec}"] = (explored(kind, g, dt), {})
    variants["[explored] rows C≈3104 all products bf16"] = (explored("allbf16", 1, jnp.bfloat16), {})
    if args.only:
        variants = {k: v for k, v in variants.items() if any(o in k for o in args.only) or k.startswith("reference")}

    ref_out = None
    timers, errs = {}, {}
    for name, (fn, opts) in variants.items():
        c = jax.jit(fn).lower(thetas).compile(compiler_options=opts or None)
        out = np.asarray(c(thetas))
        if ref_out is None:
            ref_out = out
        errs[name] = float(np.max(np.abs(out - ref_out)) / np.max(np.abs(ref_out)))
        timers[name] = _timer(c, thetas)
    best, g32, g16 = _with_gemm(timers, args.rounds)
    rows = []
    for name, (w, cpu) in best.items():
        rate = flops / w / 1e9
        rows.append({"variant": name, "wall_s": w, "cpu_s": cpu, "gflops": rate, "share_f32_gemm": rate / g32,
                     "share_bf16_gemm": rate / g16, "max_rel_err": errs[name]})
    print(f"\nKernel (per-state rewards only): S = {s} states, M = {m}, {flops / 1e9:.1f} GFLOP; GEMM 2048³ float32 "
          f"{g32:.0f} GFLOP/s, bfloat16→f32 {g16:.0f} GFLOP/s (same rounds, best of {args.rounds})")
    print(f"{'variant':64s} {'wall s':>7s} {'cpu s':>6s} {'GFLOP/s':>8s} {'%f32':>5s} {'%bf16':>6s} {'rel err':>8s}")
    for r in rows:
        print(f"{r['variant']:64s} {r['wall_s']:7.3f} {r['cpu_s']:6.2f} {r['gflops']:8.1f} {r['share_f32_gemm']:5.0%} "
              f"{r['share_bf16_gemm']:6.1%} {r['max_rel_err']:8.1e}")
    return {"states": s, "num_samples": m, "gflop": flops / 1e9, "gemm_f32_gflops": g32, "gemm_bf16_gflops": g16, "rows": rows}


def _with_gemm(timers: dict, rounds: int):
    """Interleave the timers with 2048³ GEMMs; returns (best, f32 GFLOP/s, bf16 GFLOP/s)."""
    timers = dict(timers)
    timers["GEMM f32"] = _timer(*gemm_program("float32"))
    timers["GEMM bf16"] = _timer(*gemm_program("bfloat16"))
    best = _interleaved(timers, rounds)
    g32 = 2 * 2048**3 / best.pop("GEMM f32")[0] / 1e9
    g16 = 2 * 2048**3 / best.pop("GEMM bf16")[0] / 1e9
    return best, g32, g16


def _reference_pair_prob_fn(model, index, beta, model_chunk=10, state_chunk=4096):
    """The reference pass: pair probabilities through ``predictive.state_rewards`` with
    a vmap over groups of ``model_chunk`` models (what the kernels are measured against)."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from prefekf.data.pair_scoring import segmented_cumsum, state_rewards

    s = index.states.shape[0]
    state_chunk = int(min(state_chunk, max(s, 1)))
    pad = (-s) % state_chunk
    states = jnp.asarray(np.pad(index.states, ((0, pad), (0, 0)), mode="edge"))
    reset = jnp.asarray(np.pad(index.reset, (0, pad), constant_values=True))

    def group_probs(thetas):
        r = state_rewards(model, thetas, states, state_chunk)
        c = segmented_cumsum(r, reset)
        excl = c - r
        ra = c[:, index.a_last] - excl[:, index.a_first]
        rb = c[:, index.b_last] - excl[:, index.b_first]
        return jax.nn.sigmoid(beta * (ra - rb))

    def f(thetas):
        m = thetas.shape[0]
        g = max(d for d in range(1, min(model_chunk, m) + 1) if m % d == 0)
        return jax.lax.map(group_probs, thetas.reshape(m // g, g, -1)).reshape(m, -1).T

    return f


def part_pass(args, task_bits) -> dict:
    """The whole scoring pass the active loop runs per label: M draws → probabilities of
    every pool and test pair [Q, M] → InfoGain over the pool."""
    import jax
    import numpy as np

    from prefekf.maths.scoring.acquisition import infogain
    from prefekf.learning.loop import resolve_beta
    from prefekf.data.pair_scoring import make_pair_prob_fn

    cfg, task, model, method, idx = task_bits
    m = args.num_samples
    beta = resolve_beta(cfg, task.max_len)
    n_pool = task.pool.size
    state = jax.jit(lambda k, w: method.init(k, w, 0))(jax.random.key(0), task.warmup_pairs())
    thetas = jax.jit(lambda k, st: method.sample(k, st, m), static_argnums=())(jax.random.key(1), state)
    fns = {"reference (vmap groups, f32)": _reference_pair_prob_fn(model, idx, beta, cfg.model_chunk, cfg.state_chunk)}
    for prec in ("float32", "bfloat16"):
        fns[f"kernels rows {prec}"] = make_pair_prob_fn(model, idx, beta=beta, model_chunk=cfg.model_chunk,
                                                         state_chunk=cfg.state_chunk, precision=prec)
    timers, outs, compile_s = {}, {}, {}
    for name, f in fns.items():
        t0 = time.perf_counter()
        full = jax.jit(lambda th, f=f: infogain(None, f(th)[:n_pool])).lower(thetas).compile()
        compile_s[name] = time.perf_counter() - t0
        timers[name + ": probs + InfoGain"] = _timer(full, thetas)
        probs_only = jax.jit(f)
        outs[name] = np.asarray(probs_only(thetas))
        timers[name + ": probs"] = _timer(probs_only, thetas)
    best, g32, g16 = _with_gemm(timers, args.rounds)
    print(f"\nScoring pass (pool {n_pool} + test {task.test.size} pairs, {idx.states.shape[0]} states, M = {m}, "
          f"posterior draws after warm-up); GEMM f32 {g32:.0f}, bf16 {g16:.0f} GFLOP/s")
    print(f"{'pass':58s} {'wall s':>7s} {'cpu s':>6s}")
    for k, (w, c) in best.items():
        print(f"{k:58s} {w:7.3f} {c:6.2f}")
    print("compile s (probs + InfoGain): " + ", ".join(f"{k}: {v:.2f}" for k, v in compile_s.items()))
    ref = outs["reference (vmap groups, f32)"]
    diffs = {k: float(np.max(np.abs(v - ref))) for k, v in outs.items()}
    print("max |Δp| against the reference: " + ", ".join(f"{k}: {v:.1e}" for k, v in diffs.items()))
    return {"gemm_f32_gflops": g32, "gemm_bf16_gflops": g16, "best": best, "max_abs_dp": diffs, "compile_s": compile_s}


def _beliefs_random(task_bits, budget: int, seed: int):
    """EKF beliefs (mean, cov) after warm-up and after each of ``budget`` random labels."""
    import jax
    import numpy as np

    _, task, _, method, _ = task_bits
    state = jax.jit(lambda k, w: method.init(k, w, 0))(jax.random.key(seed), task.warmup_pairs())
    update = jax.jit(method.update)
    order = np.random.default_rng(seed).choice(task.pool.size, budget, replace=False)
    out = [(np.asarray(state.mean), np.asarray(state.cov))]
    for i in order:
        state, _ = update(jax.random.key(0), state, task.pool_pair(int(i)))
        out.append((np.asarray(state.mean), np.asarray(state.cov)))
    return out


def part_bf16(args, task_bits) -> dict:
    """An active InfoGain run driven by float32 scoring; at every step the same M draws are
    also scored in bfloat16. Counts how often the arg-max query differs, the float32
    InfoGain lost by the bf16 choice, the probability differences, and the test
    log-likelihood of both predictives. Records the beliefs for the ESS part."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from prefekf.maths.scoring.acquisition import infogain, select
    from prefekf.learning.loop import resolve_beta
    from prefekf.maths.evaluation.metrics import log_likelihood
    from prefekf.data.pair_scoring import make_pair_prob_fn

    cfg, task, model, method, idx = task_bits
    m, n_pool, budget = args.num_samples, task.pool.size, args.budget
    beta = resolve_beta(cfg, task.max_len)
    fns = {p: make_pair_prob_fn(model, idx, beta=beta, model_chunk=cfg.model_chunk, state_chunk=cfg.state_chunk, precision=p)
           for p in ("float32", "bfloat16")}

    def score(f):
        def g(key, state, asked):
            probs = f(method.sample(key, state, m))
            ig = infogain(None, probs[:n_pool])
            i, _ = select(ig, asked)
            return i, ig, probs
        return jax.jit(g)

    scorers = {p: score(f) for p, f in fns.items()}
    state = jax.jit(lambda k, w: method.init(k, w, 0))(jax.random.key(cfg.seed), task.warmup_pairs())
    update = jax.jit(method.update)
    asked = jnp.zeros((n_pool,), bool)
    beliefs = [(np.asarray(state.mean), np.asarray(state.cov))]
    rec = []
    keys = jax.random.split(jax.random.key(123), budget + 1)
    for t in range(budget + 1):
        i32, ig32, p32 = scorers["float32"](keys[t], state, asked)
        i16, _, p16 = scorers["bfloat16"](keys[t], state, asked)
        ig32, p32, p16 = np.asarray(ig32), np.asarray(p32), np.asarray(p16)
        i32, i16 = int(i32), int(i16)
        avail = ~np.asarray(asked)
        rank = int(np.sum(ig32[avail] > ig32[i16]))  # 0: bf16 picked the f32 best
        mean32, mean16 = p32[n_pool:].mean(1), p16[n_pool:].mean(1)
        rec.append({"step": t, "same_query": i32 == i16, "f32_rank_of_bf16_choice": rank,
                    "infogain_lost_frac": float(1 - ig32[i16] / ig32[i32]) if ig32[i32] > 0 else 0.0,
                    "max_abs_dp": float(np.max(np.abs(p32 - p16))), "mean_abs_dp": float(np.mean(np.abs(p32 - p16))),
                    "max_abs_dp_predictive": float(np.max(np.abs(mean32 - mean16))),
                    "test_ll_f32": float(log_likelihood(mean32, task.test_y)), "test_ll_bf16": float(log_likelihood(mean16, task.test_y))})
        if t == budget:
            break
        asked = asked.at[i32].set(True)
        state, _ = update(keys[t], state, task.pool_pair(i32))
        beliefs.append((np.asarray(state.mean), np.asarray(state.cov)))
    same = sum(r["same_query"] for r in rec)
    lost = [r["infogain_lost_frac"] for r in rec if not r["same_query"]]
    print(f"\nbf16 vs float32 scoring on one active run (float32 choices drive it; {len(rec)} scorings, same draws):")
    print(f"  same arg-max query: {same}/{len(rec)}; where different: f32 rank of the bf16 choice "
          f"{[r['f32_rank_of_bf16_choice'] for r in rec if not r['same_query']]}, f32 InfoGain lost "
          f"{100 * np.median(lost) if lost else 0:.2f} % median, {100 * max(lost) if lost else 0:.2f} % max")
    print(f"  per-model pair probabilities: max |Δp| {max(r['max_abs_dp'] for r in rec):.1e}, mean |Δp| "
          f"{np.mean([r['mean_abs_dp'] for r in rec]):.1e}; predictive mean on test pairs max |Δp| "
          f"{max(r['max_abs_dp_predictive'] for r in rec):.1e}")
    print(f"  test log-likelihood of the predictive, largest |f32 − bf16| over steps "
          f"{max(abs(r['test_ll_f32'] - r['test_ll_bf16']) for r in rec):.1e} (final f32 {rec[-1]['test_ll_f32']:.4f}, "
          f"bf16 {rec[-1]['test_ll_bf16']:.4f})")
    return {"steps": rec, "same_query": same, "beliefs": beliefs}


def _ess_table(beliefs, m: int, lags=(1, 2, 5, 10), thresholds=(0.5, 0.3), rolling=(2, 4)) -> dict:
    """ESS of M draws from belief s reweighted to belief s + k; passes a redraw rule needs;
    ESS of a rolling refresh (1/R of the draws redrawn per label, mixture weights)."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from prefekf.maths.scoring import amortised as am

    steps = len(beliefs)
    means = jnp.asarray(np.stack([b[0] for b in beliefs]))
    covs = jnp.asarray(np.stack([b[1] for b in beliefs]))
    draw = jax.jit(am.draw, static_argnums=3)
    ess_of = jax.jit(lambda d, mu, cov: am.effective_sample_size(am.importance_weights(d, mu, cov)))
    keys = jax.random.split(jax.random.key(7), steps)
    draws = [draw(keys[s], means[s], covs[s], m) for s in range(steps)]
    lag_rows = {}
    for k in lags:
        vals = [float(ess_of(draws[s], means[s + k], covs[s + k])) for s in range(steps - k)]
        if vals:
            lag_rows[k] = {"median": float(np.median(vals)), "min": float(np.min(vals)), "max": float(np.max(vals))}
    policy = {}
    for tau in thresholds:
        src, passes, low = 0, 1, []
        for t in range(1, steps):
            e = float(ess_of(draws[src], means[t], covs[t]))
            if e < tau * m:
                src, passes = t, passes + 1
            else:
                low.append(e)
        policy[tau] = {"passes": passes, "scorings": steps, "min_ess_kept": float(min(low)) if low else float("nan")}
    roll = {}
    mix = jax.jit(lambda z, mu, cov, mus, covs_, counts: am.gaussian_logpdf(z, mu, cov) - am.mixture_log_density(z, mus, covs_, counts))
    for r in rolling:
        g = m // r
        zs, src = [], []
        ess_vals = []
        for t in range(steps):
            z_new = draws[t].z[:g]  # redraw one group per label from belief t
            zs = (zs + [z_new])[-r:]
            src = (src + [t])[-r:]
            z = jnp.concatenate(zs)
            counts = jnp.asarray([float(x.shape[0]) for x in zs])
            lw = mix(z, means[t], covs[t], means[jnp.asarray(src)], covs[jnp.asarray(src)], counts)
            w = jax.nn.softmax(lw)
            if t >= r - 1:
                ess_vals.append(float(am.effective_sample_size(w)))
        roll[r] = {"pass_fraction": 1 / r, "ess_median": float(np.median(ess_vals)), "ess_min": float(np.min(ess_vals)),
                   "draws": g * r}
    return {"lags": lag_rows, "policy": policy, "rolling": roll}


def part_ess(args, task_bits, active_beliefs=None) -> dict:
    cfg, *_ = task_bits
    runs = {}
    for v in args.obs_vars:
        bits = task_bits
        if v != cfg.method_options.get("obs_var", 0.07):
            import prefekf

            c2 = cfg.replace(method_options={**cfg.method_options, "obs_var": v})
            model, method = prefekf.build_method(c2, task_bits[1].dataset.obs_dim, task_bits[1].max_len)
            bits = (c2, task_bits[1], model, method, task_bits[4])
        for seed in args.ess_seeds:
            runs[f"random V={v} seed={seed}"] = _ess_table(_beliefs_random(bits, args.budget, seed), args.num_samples)
    if active_beliefs is not None:
        runs["active InfoGain V=0.07 seed=0 (bf16 part's run)"] = _ess_table(active_beliefs, args.num_samples)
    print(f"\nESS of M = {args.num_samples} reused draws (d = {cfg.subspace_dim}), EKF beliefs over {args.budget} labels:")
    print(f"{'run':46s} " + " ".join(f"{'k=' + str(k):>15s}" for k in (1, 2, 5, 10)) + "   passes τ=0.5  τ=0.3   rolling R=2 / R=4 ESS median (min)")
    for name, t in runs.items():
        lag = " ".join(f"{t['lags'][k]['median']:5.1f} ({t['lags'][k]['min']:4.1f}-{t['lags'][k]['max']:4.1f})" if k in t["lags"] else " " * 15
                       for k in (1, 2, 5, 10))
        pol = f"{t['policy'][0.5]['passes']:>5d}/{t['policy'][0.5]['scorings']} {t['policy'][0.3]['passes']:>5d}"
        rl = " / ".join(f"{t['rolling'][r]['ess_median']:.1f} ({t['rolling'][r]['ess_min']:.1f})" for r in (2, 4))
        print(f"{name:46s} {lag}   {pol}    {rl}")
    print("  (lag columns: median (min-max) over start steps; passes: full scoring passes a redraw rule "
          "'ESS < τ·M' needs over the run; rolling: 1/R of the draws redrawn and rescored per label)")
    return runs


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--part", choices=["all", "kernel", "pass", "bf16", "ess"], default="all")
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--num-samples", type=int, default=100)
    ap.add_argument("--only", nargs="*", help="kernel variants whose name contains one of these")
    ap.add_argument("--budget", type=int, default=60, help="labels for the bf16 and ESS parts")
    ap.add_argument("--obs-vars", type=float, nargs="*", default=[0.07, 0.035], help="EKF V values for the ESS part")
    ap.add_argument("--ess-seeds", type=int, nargs="*", default=[0, 1])
    args = ap.parse_args()
    if args.quick:
        args.rounds, args.budget, args.obs_vars, args.ess_seeds = min(args.rounds, 2), min(args.budget, 6), [0.07], [0]
    bits = _task(args.quick)
    res = Results("scoring", quick=args.quick)
    out = res.data
    from prefekf.maths.scoring.state_rewards import cpu_has_bf16_matmul

    out["cpu_has_bf16_matmul"] = cpu_has_bf16_matmul()
    if args.part in ("all", "kernel"):
        out["kernel"] = part_kernel(args, bits)
    if args.part in ("all", "pass"):
        out["pass"] = part_pass(args, bits)
    active = None
    if args.part in ("all", "bf16"):
        out["bf16"] = part_bf16(args, bits)
        active = out["bf16"].pop("beliefs")
    if args.part in ("all", "ess"):
        out["ess"] = part_ess(args, bits, active)
    print(f"\nwrote {res.save()}")


if __name__ == "__main__":
    main()
