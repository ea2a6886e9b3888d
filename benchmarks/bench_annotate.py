"""Annotation app benchmark: how long after an answer the next query is there.

    python benchmarks/bench_annotate.py                      # halfcheetah-mixed, pool 150,000, M = 100
    python benchmarks/bench_annotate.py --quick              # synthetic, small, to check the script

A server (FastAPI + uvicorn, in this process) serves an AnnotationSession; a client
answers over HTTP like the page does: it fetches the query (and, with rendering, both
videos), "watches" for --think seconds, then posts the synthetic annotator's answer. For
each answer after the warm-up it records

    query   answer posted → the next query's JSON received (id and media URLs)
    media   answer posted → both of the next query's videos received (rendering mode)

and the share of transitions a finished speculation served. Modes: ``plain`` (no video:
plots) and ``render`` (MuJoCo WebM videos); ``nospec`` (no speculation, plots) shows
what the precomputation buys. Then ``prefekf run`` with the same config and seed runs,
and its final test log-likelihood is compared with the session's (they must be equal:
the session uses run's key schedule). Prints a table; writes
benchmarks/results/annotate-<date>.json. Uses ``common.py`` beside it (a sibling import).
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import threading
import time
from pathlib import Path

from common import Results

os.environ.setdefault("MUJOCO_GL", "egl")


def _serve(session, media):
    import uvicorn

    from prefekf.app import create_app

    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    srv = uvicorn.Server(uvicorn.Config(create_app(session, media), host="127.0.0.1", port=port, log_level="warning"))
    t = threading.Thread(target=srv.run, daemon=True)
    t.start()
    while not srv.started:
        time.sleep(0.05)
    return srv, t, f"http://127.0.0.1:{port}"


def _pct(xs, q):
    import numpy as np

    return float(np.percentile(np.asarray(xs), q)) if xs else float("nan")


def session_mode(config, mode: str, think: float, answers: int | None) -> dict:
    import httpx

    from prefekf.app import AnnotationSession, Media
    from prefekf.app.records import dataset_fingerprint
    from prefekf.data.datasets import load_dataset

    ds = load_dataset(config.task.dataset, seed=config.task.dataset_seed, require_rewards=False)
    tmp = tempfile.mkdtemp(prefix="bench-annotate-")
    media = Media(ds, dataset_fingerprint(ds), render=mode == "render", cache_dir=Path(tmp) / "media")
    t0 = time.perf_counter()
    session = AnnotationSession(config, Path(tmp) / "answers.db", annotator="bench", dataset=ds, speculate=mode != "nospec",
                                on_media=media.prerender)
    startup = time.perf_counter() - t0
    srv, thread, base = _serve(session, media)
    lat_q, lat_m, first_pool = [], [], None
    n_total = session.total if answers is None else min(session.total, session.engine.num_warmup + answers)
    try:
        with httpx.Client(base_url=base, timeout=120) as c:
            q = c.get("/api/query").json()
            for i in range(n_total):
                if q.get("done"):
                    break
                if media.kind == "video":
                    for side in ("left", "right"):
                        c.get(q["media"][side]).raise_for_status()
                time.sleep(think)  # the person watches
                pending = session.next_query("bench")  # the same query, to read the oracle's answer
                a = session.oracle_answer(pending)
                screen = "left" if a == pending.left else "right"
                t_ans = time.perf_counter()
                c.post("/api/answer", json={"query_id": q["query_id"], "answer": screen, "annotator": "bench",
                                            "answer_id": f"bench-{i:06d}"}).raise_for_status()
                q = c.get("/api/query").json()
                t_q = time.perf_counter() - t_ans
                if not q.get("done") and media.kind == "video":
                    for side in ("left", "right"):
                        c.get(q["media"][side]).raise_for_status()
                t_m = time.perf_counter() - t_ans
                phase_done = i + 1 - session.engine.num_warmup  # labels after the warm-up
                if phase_done == 0:
                    first_pool = t_q
                elif phase_done > 0 and not q.get("done"):
                    lat_q.append(t_q)
                    lat_m.append(t_m)
            state = c.get("/api/state").json()
    finally:
        srv.should_exit = True
        thread.join(10)
        spec = dict(session.speculation)
        session.close()
        media.close()
    return {"mode": mode, "media": media.kind, "startup_s": startup, "answers": state["num_answers"], "measured": len(lat_q),
            "query_p50_s": _pct(lat_q, 50), "query_p95_s": _pct(lat_q, 95), "query_max_s": max(lat_q) if lat_q else None,
            "media_p50_s": _pct(lat_m, 50) if media.kind == "video" else None,
            "media_p95_s": _pct(lat_m, 95) if media.kind == "video" else None,
            "warmup_to_first_query_s": first_pool, "speculation": spec, "final_test_loglik": state["test_loglik"],
            "posterior_digest": state["posterior_digest"], "done": state["done"]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--task", default="halfcheetah-mixed")
    ap.add_argument("--pool-size", type=int, default=150_000)
    ap.add_argument("--num-samples", type=int, default=100)
    ap.add_argument("--budget", type=int, default=60)
    ap.add_argument("--think", type=float, default=3.0, help="seconds the simulated person watches each query")
    ap.add_argument("--modes", default="plain,render", help="comma-separated: plain, render, nospec")
    ap.add_argument("--nospec-answers", type=int, default=15, help="labels answered in the nospec mode")
    ap.add_argument("--no-run-check", action="store_true", help="skip the prefekf run comparison")
    ap.add_argument("--quick", action="store_true", help="synthetic task, small sizes, short think time")
    args = ap.parse_args()

    import prefekf

    res = Results("annotate", quick=args.quick)
    if args.quick:
        config = prefekf.RunConfig(dataset="synthetic", segment_length=10, pool_size=500, test_size=200, budget=12, warmup=4,
                                   num_samples=8, subspace_dim=20)
        args.think = min(args.think, 0.3)
    else:
        config = prefekf.RunConfig(dataset=args.task, pool_size=args.pool_size, num_samples=args.num_samples, budget=args.budget)
    results = []
    for mode in [m.strip() for m in args.modes.split(",") if m.strip()]:
        n = args.nospec_answers if mode == "nospec" else None
        print(f"[{mode}] serving {config.task.dataset}, pool {config.task.pool_size}, M = {config.method.num_samples}, "
              f"think {args.think} s …", flush=True)
        results.append(session_mode(config, mode, args.think, n))
        print(json.dumps(results[-1]), flush=True)
    check = None
    if not args.no_run_check:
        print("[check] prefekf run with the same config and seed …", flush=True)
        ref = prefekf.run(config)
        full = [r for r in results if r["done"] and r["mode"] != "nospec"]
        check = {"run_final_test_loglik": ref.final["test_loglik"],
                 "run_posterior_digest": prefekf.app.posterior_digest(ref.state),
                 "equal": all(r["final_test_loglik"] == ref.final["test_loglik"] for r in full) if full else None,
                 "digest_equal": all(r["posterior_digest"] == prefekf.app.posterior_digest(ref.state) for r in full) if full else None,
                 "run_mean_acquire_s": ref.summary["timing"]["total_acquire_s"] / max(1, config.budget)}
    res.data |= {"config": {"task": config.task.dataset, "pool_size": config.task.pool_size, "num_samples": config.method.num_samples,
                            "budget": config.budget, "warmup": config.task.warmup, "think_s": args.think},
                 "modes": results, "run_check": check}
    print()
    print(f"{'mode':8s} {'media':6s} {'n':>4s} {'query p50':>10s} {'query p95':>10s} {'media p50':>10s} {'media p95':>10s} "
          f"{'1st query':>10s}  speculation hit/late/miss")
    for r in results:
        f = lambda v: f"{v:9.3f}s" if isinstance(v, float) else f"{'—':>10s}"  # noqa: E731
        s = r["speculation"]
        print(f"{r['mode']:8s} {r['media']:6s} {r['measured']:4d} {f(r['query_p50_s'])} {f(r['query_p95_s'])} {f(r['media_p50_s'])} "
              f"{f(r['media_p95_s'])} {f(r['warmup_to_first_query_s'])}  {s['hit']}/{s['late']}/{s['miss']}")
    if check is not None:
        print(f"final test log-lik: session {[r['final_test_loglik'] for r in results]} vs prefekf run "
              f"{check['run_final_test_loglik']} → equal: {check['equal']}, posterior digest equal: {check['digest_equal']}; "
              f"prefekf run's mean acquisition pass {check['run_mean_acquire_s']:.2f} s")
    print(f"→ {res.save()}")


if __name__ == "__main__":
    main()
