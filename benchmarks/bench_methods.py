"""Method benchmark: all five posterior methods × {random, active} on a built-in MuJoCo
task and a SOAR task, in one invocation; then scaling with M and with network size.

    python benchmarks/bench_methods.py                  # comparison + scaling
    python benchmarks/bench_methods.py --part compare   # only the comparison table
    python benchmarks/bench_methods.py --part scaling   # only the scaling tables
    python benchmarks/bench_methods.py --quick          # tiny sizes, to check the script

Every run executes in its own subprocess: ``bench_core.py``'s measured run (peak RSS per
run). Ratios are each baseline's total time over PreferenceEKF's, same task and variant,
same invocation of this script. Writes benchmarks/results/methods-<date>.json (and .md)
and prints the tables. Uses ``common.py`` beside it (a sibling import).
"""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

from common import Results, markdown_table, run_child

HERE = Path(__file__).resolve().parent
CORE = HERE / "bench_core.py"  # its "run" child: one prefekf.run, timed

METHODS = ("ekf", "ensemble", "dropout", "laplace", "llmcmc")
SOAR_ROOT = HERE.parents[1] / "shared" / "data" / "soar"
M_GRID = (5, 15, 30, 50, 75, 100, 150)
# (hidden widths) grid; depth 2 and 3. Parameter counts for the 17-d HalfCheetah/Walker states.
# Trimmed from the paper's widths 32…1024: on 2 CPU cores, scoring the pool with M = 100
# models costs ≈ 2·P FLOPs per (state, model) — at width 512 (P ≈ 272K) about 20 s per
# label, at 1024 (P ≈ 1.07M) over a minute — so the grid stops at 256.
NET_GRID = ((32, 32), (64, 64), (128, 128), (256, 256), (64, 64, 64), (256, 256, 256))


def _soar_task() -> str | None:
    if not SOAR_ROOT.is_dir():
        return None
    tasks = sorted(p.parent for p in SOAR_ROOT.glob("*/*/success"))
    return str(tasks[0]) if tasks else None


def _run(config: dict) -> dict:
    try:
        # the tables were measured with the paper's option defaults (the fixed subspace)
        return run_child(CORE, "run", {"config": {"option_defaults": "paper", **config}})
    except RuntimeError as e:  # keep going; the table shows the failure
        return {"error": str(e)[-500:], **{k: config.get(k) for k in ("method", "acquisition", "dataset")}}


def _ratio(rows: list[dict], key: str = "total_s") -> None:
    ref = {(r["dataset"], r["acquisition"]): r[key] for r in rows if r.get("method") == "ekf" and "error" not in r}
    for r in rows:
        if "error" not in r and (r["dataset"], r["acquisition"]) in ref:
            r["ratio_to_ekf"] = r[key] / ref[(r["dataset"], r["acquisition"])]


def _table(title: str, rows: list[dict], cols: list[tuple[str, str, str]]) -> str:
    ok = [r for r in rows if "error" not in r]
    failed = [f"FAILED {r.get('dataset')} {r.get('method')}/{r.get('acquisition')}: {r['error'].splitlines()[-1][:120]}"
              for r in rows if "error" in r]
    return "\n".join([f"\n{title}", markdown_table(ok, cols), *failed])


def compare(quick: bool, mujoco: str) -> list[dict]:
    tasks = [mujoco] + ([t] if (t := _soar_task()) else [])
    base = dict(pool_size=3000, test_size=300, budget=5) if quick else {}
    rows = []
    for task in tasks:
        for method in METHODS:
            for acq in ("infogain", "random"):
                cfg = {"dataset": task, "method": method, "acquisition": acq, **base}
                if quick and method == "llmcmc":
                    cfg["method_options"] = {"initial_warmup": 50, "initial_samples": 50, "update_samples": 50}
                r = _run(cfg)
                r["dataset"] = Path(task).name if "/" in task else task
                rows.append(r)
                print(f"  {r['dataset']} {method}/{acq}: {r.get('total_s', float('nan')):.1f} s", file=sys.stderr, flush=True)
    _ratio(rows)
    return rows


def scaling(quick: bool, task: str) -> dict:
    # Trimmed from the paper's setting so the grid fits on 2 cores: budget 20 labels
    # (10 for network size), pool 20K, test 1000. The ensemble is trimmed where its
    # 420 steps × members per label would take longer than ~3 min per run.
    base = dict(dataset=task, acquisition="infogain", pool_size=20_000, test_size=1000, budget=20)
    if quick:
        base.update(pool_size=2000, test_size=200, budget=3)
    m_rows, n_rows = [], []
    for method in ("ekf", "ensemble", "dropout"):
        for m in M_GRID[:2] if quick else M_GRID:
            if method == "ensemble" and m > 50 and not quick:
                continue
            r = _run({**base, "method": method, "num_samples": m})
            r["num_samples"] = m
            m_rows.append(r)
            print(f"  M={m} {method}: {r.get('total_s', float('nan')):.1f} s", file=sys.stderr, flush=True)
    for method in ("ekf", "ensemble", "dropout"):
        for hidden in NET_GRID[:2] if quick else NET_GRID:
            r = _run({**base, "budget": base["budget"] if quick else 10, "method": method, "hidden": list(hidden)})
            r["hidden"] = "x".join(map(str, hidden))
            n_rows.append(r)
            print(f"  hidden={hidden} {method}: {r.get('total_s', float('nan')):.1f} s", file=sys.stderr, flush=True)
    return {"vs_M": m_rows, "vs_network": n_rows}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--part", choices=("compare", "scaling", "all"), default="all")
    ap.add_argument("--dataset", default="halfcheetah-mixed", help="built-in MuJoCo task for the comparison")
    ap.add_argument("--scaling-dataset", default="walker2d-mixed", help="task for the scaling runs (paper: Walker)")
    a = ap.parse_args()
    for name in {a.dataset, a.scaling_dataset}:  # generate/cache outside the timed runs
        subprocess.run([sys.executable, "-m", "prefekf.cli", "datasets", name], check=True, capture_output=True)
    res = Results("methods", quick=a.quick)
    results = res.data
    results["quick"] = a.quick
    out = []
    if a.part in ("compare", "all"):
        results["compare"] = compare(a.quick, a.dataset)
        out.append(_table("Methods × {active (infogain), random}, paper defaults", results["compare"], [
            ("task", "dataset", "s"), ("method", "method", "s"), ("variant", "acquisition", "s"),
            ("total s", "total_s", ".1f"), ("× EKF", "ratio_to_ekf", ".1f"), ("update ms/label", "update_ms_per_label", ".1f"),
            ("acquire ms/label", "acquire_ms_per_label", ".0f"), ("compile s", "compile_s", ".1f"),
            ("peak RSS MB", "peak_rss_mb", ".0f"), ("warm-up LL", "warmup_loglik", ".4f"), ("final LL", "final_loglik", ".4f"),
            ("final ECE", "final_ece", ".3f")]))
    if a.part in ("scaling", "all"):
        results["scaling"] = scaling(a.quick, a.scaling_dataset)
        out.append(_table("Scaling with M (active InfoGain)", results["scaling"]["vs_M"], [
            ("method", "method", "s"), ("M", "num_samples", "d"), ("total s", "total_s", ".1f"),
            ("update ms/label", "update_ms_per_label", ".1f"), ("acquire ms/label", "acquire_ms_per_label", ".0f"),
            ("peak RSS MB", "peak_rss_mb", ".0f"), ("final LL", "final_loglik", ".4f")]))
        out.append(_table("Scaling with network size (active InfoGain)", results["scaling"]["vs_network"], [
            ("method", "method", "s"), ("hidden", "hidden", "s"), ("params", "num_params", "d"), ("total s", "total_s", ".1f"),
            ("update ms/label", "update_ms_per_label", ".1f"), ("acquire ms/label", "acquire_ms_per_label", ".0f"),
            ("peak RSS MB", "peak_rss_mb", ".0f"), ("final LL", "final_loglik", ".4f")]))
    m = results["machine"]
    text = f"prefekf method benchmark — {m['date']} — {m['cpu']} × {m['cpu_count']} cores\n" + "\n".join(out)
    print(text)
    path = res.save()
    path.with_suffix(".md").write_text(text + "\n")
    print(f"\nwritten {path}")


if __name__ == "__main__":
    main()
