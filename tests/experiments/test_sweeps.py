"""Sweeps: grid expansion, run ids, spec files, presets, the CLI's multi-value options,
failure collection, resuming after SIGKILL, and a tiny preset through Ray's local
instance followed by the report."""

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from typer.testing import CliRunner

from prefekf.cli import app
from prefekf.learning.config import ConfigError
from prefekf.experiments import sweeps
from prefekf.experiments.rundir import FINAL_FILES, is_complete, run_status
from prefekf.experiments.sweeps.presets import SMALL_BASE

TINY = {"budget": 3, "pool_size": 200, "test_size": 100, "subspace_dim": 10, "num_samples": 8, "segment_length": 10}
TINY_FLAGS = ["--budget", "3", "--pool-size", "200", "--test-size", "100", "--subspace-dim", "10",
              "--num-samples", "8", "--segment-length", "10"]
TIMING_COLUMNS = ("update_s", "acquire_s", "eval_s")


def _cli(args):
    return CliRunner().invoke(app, args, catch_exceptions=False)


def test_random_querying_is_in_the_grid_by_default():
    spec = sweeps.SweepSpec(tasks=("synthetic",), seeds=(0, 1), methods=("ekf",), base=TINY)
    runs = sweeps.plan(spec)
    assert sorted((r.config.acquisition.name, r.config.seed) for r in runs) == [("infogain", 0), ("infogain", 1), ("random", 0), ("random", 1)]
    assert all(r.config.budget == 3 and r.config.task.dataset == "synthetic" for r in runs)
    assert len(sweeps.plan(spec.replace(include_random=False))) == 2
    assert len(sweeps.plan(spec.replace(acquisitions=("infogain", "random", "entropy")))) == 6


def test_run_ids_deterministic_readable_and_config_sensitive():
    spec = sweeps.SweepSpec(tasks=("default", "synthetic"), seeds=(3,), methods=("ekf", "ensemble"), base=TINY,
                            grid={"num_samples": (4, 8)})
    a, b = sweeps.plan(spec), sweeps.plan(spec)
    assert [r.run_id for r in a] == [r.run_id for r in b]
    assert len({r.run_id for r in a}) == len(a) == 2 * 2 * 2 * 2
    ids = {r.run_id for r in a}
    assert any(i.startswith("halfcheetah-mixed/ekf_infogain_M-4_seed3_") for i in ids)  # 'default' resolved
    assert any(i.startswith("synthetic/ensemble_random_M-8_seed3_") for i in ids)
    other = {r.run_id for r in sweeps.plan(spec.replace(base={**TINY, "budget": 4}))}
    assert not ids & other  # a changed setting never reuses a directory


def test_method_options_apply_to_methods_that_have_them():
    spec = sweeps.SweepSpec(tasks=("synthetic",), methods=("ekf", "ensemble"), base={**TINY, "method_options": {"update_steps": 7}})
    by_method = {r.config.method.name: r.config.method.options for r in sweeps.plan(spec)}
    assert by_method == {"ekf": {"subspace_dim": 10}, "ensemble": {"update_steps": 7}}
    with pytest.raises(ConfigError, match="bogus"):
        sweeps.plan(spec.replace(base={"method_options": {"bogus": 1}}))
    strict = spec.replace(base=TINY, method_overrides={"ensemble": {"method_options": {"n_linearize": 2}}})
    with pytest.raises(ConfigError, match="n_linearize"):
        sweeps.plan(strict)
    axis = spec.replace(base=TINY, grid={"method_options.update_steps": [5, 20]})
    runs = sweeps.plan(axis)
    assert len(runs) == 2 + 4  # the EKF has no update_steps: one EKF run per acquisition, not two


@pytest.mark.parametrize("suffix", [".toml", ".yaml"])
def test_spec_file_and_flags_override(tmp_path, suffix):
    text = {
        ".toml": 'preset = "main"\ntasks = ["synthetic"]\nseeds = "0-2"\nmethods = ["ekf", "ensemble"]\n'
                 '[base]\nbudget = 3\n[grid]\nnum_samples = [4, 8]\n[method_overrides.ensemble.method_options]\nupdate_steps = 5\n',
        ".yaml": "preset: main\ntasks: [synthetic]\nseeds: 0-2\nmethods: [ekf, ensemble]\nbase: {budget: 3}\n"
                 "grid: {num_samples: [4, 8]}\nmethod_overrides: {ensemble: {method_options: {update_steps: 5}}}\n",
    }[suffix]
    path = tmp_path / f"sweep{suffix}"
    path.write_text(text)
    spec = sweeps.resolve_spec(spec_file=path, seeds=[7], base={"pool_size": 200})
    assert spec.name == "main" and spec.seeds == (7,) and spec.methods == ("ekf", "ensemble")
    assert spec.base["budget"] == 3 and spec.base["pool_size"] == 200 and spec.base["test_size"] == SMALL_BASE["test_size"]
    runs = sweeps.plan(spec)
    assert len(runs) == 2 * 2 * 2
    assert {r.config.method.options.get("update_steps") for r in runs if r.config.method.name == "ensemble"} == {5}
    bad = tmp_path / f"bad{suffix}"
    bad.write_text("tasks = 3\n" if suffix == ".toml" else "tasks: 3\n")
    with pytest.raises(ConfigError, match=rf"bad{suffix}.*tasks"):
        sweeps.resolve_spec(spec_file=bad)
    typo = tmp_path / f"typo{suffix}"
    typo.write_text("metods = ['ekf']\n" if suffix == ".toml" else "metods: [ekf]\n")
    with pytest.raises(ConfigError, match="metods"):
        sweeps.resolve_spec(spec_file=typo)
    # --methods narrows the grid: the overrides of the methods it leaves out go with them
    narrowed = sweeps.resolve_spec(spec_file=path, methods=["ekf"])
    assert narrowed.method_overrides == {} and {r.config.method.name for r in sweeps.plan(narrowed)} == {"ekf"}
    with pytest.raises(ConfigError, match="method_overrides.ensemble: method not in this sweep"):
        sweeps.plan(spec.replace(methods=("ekf",)))  # a spec that names an override of a method it lacks: a typo guard


def test_presets_small_and_paper_scale(tmp_path):
    soar = tmp_path / "soar"
    for task in ("scene_a/task_1", "scene_b/task_2"):
        (soar / task / "success").mkdir(parents=True)
        (soar / task / "failure").mkdir(parents=True)
    for name in sweeps.PRESETS:
        small = sweeps.preset(name, soar_root=soar)
        paper = sweeps.preset(name, paper_scale=True, soar_root=soar)
        assert small.seeds == (0, 1, 2) and paper.seeds == tuple(range(12))
        assert len(sweeps.plan(small)) > 0
        assert "budget" not in paper.base and "pool_size" not in paper.base
    main = sweeps.preset("main")
    assert main.methods == ("ekf", "ensemble", "dropout", "laplace", "llmcmc") and main.all_acquisitions == ("infogain", "random")
    assert main.tasks == ("halfcheetah-mixed", "hopper-mixed", "walker2d-mixed", "maze2d-umaze", "maze2d-medium",
                          "maze2d-large") and main.base["budget"] == 20
    assert sweeps.preset("acquisition").all_acquisitions == ("disagreement", "entropy", "random")
    assert sweeps.preset("same-m").base["num_samples"] == 5
    sc = sweeps.plan(sweeps.preset("same-compute"))
    assert {r.config.method.options.get("update_steps") for r in sc if r.config.method.name != "ekf"} == {sweeps.SAME_COMPUTE_UPDATE_STEPS}
    assert all(r.config.task.warmup == 0 and r.config.get("subspace") in ("random", None) for r in sweeps.plan(sweeps.preset("no-warmup")))
    assert all(r.config.get("subspace") == "random" for r in sweeps.plan(sweeps.preset("no-warmup")) if r.config.method.name == "ekf")
    assert sweeps.preset("scaling-m", paper_scale=True).grid["num_samples"] == (5, 15, 30, 50, 75, 100, 150)
    hidden = sweeps.preset("scaling-params", paper_scale=True).grid["hidden"]
    assert (32, 32) in hidden and (1024, 1024, 1024) in hidden
    assert set(sweeps.preset("subspace-ablation").grid["subspace"]) == {"svd", "random"}
    assert len(sweeps.preset("soar", soar_root=soar).tasks) == 2
    (tmp_path / "empty").mkdir()
    with pytest.raises(ConfigError, match="no SOAR task"):
        sweeps.preset("soar", soar_root=tmp_path / "empty")
    with pytest.raises(ConfigError, match="no such directory"):
        sweeps.preset("soar", soar_root=tmp_path / "missing")
    with pytest.raises(ConfigError, match="preset"):
        sweeps.preset("nope")


def test_cli_space_separated_lists_and_errors(tmp_path):
    out = tmp_path / "res"
    res = _cli(["sweep", "--tasks", "synthetic", "default", "--seeds", "0", "1", "--methods", "ekf", "ensemble",
                "--option", "update_steps=20", *TINY_FLAGS, "--out", str(out), "--dry-run"])
    assert res.exit_code == 0, res.output
    lines = [ln for ln in res.output.splitlines() if ln.startswith("todo")]
    assert len(lines) == 2 * 2 * 2 * 2 and "16 runs" in res.output
    res = _cli(["sweep", "--tasks", "synthetic", "--seeds", "0-2", "--methods", "ekf,ensemble", "--no-random",
                "--grid", "hidden=16x16,32x32", *TINY_FLAGS, "--out", str(out), "--dry-run"])
    assert res.exit_code == 0, res.output
    assert "12 runs" in res.output and "hidden-16x16" in res.output and "random" not in res.output.replace("--no-random", "")
    for args, needle in [(["--tasks", "no-such-task"], "no-such-task"), (["--methods", "bogus"], "bogus"),
                         (["--acquisitions", "bogus"], "bogus"), (["--budget", "-1"], "budget"),
                         (["--option", "nope=1"], "nope"), (["--preset", "nope"], "nope"),
                         (["--spec", str(tmp_path / "missing.toml")], "missing.toml")]:
        res = _cli(["sweep", *args, "--out", str(out), "--dry-run"])
        assert res.exit_code == 2, (args, res.output)
        assert needle in res.output and "Traceback" not in res.output, res.output
    assert not out.exists()


def test_failed_run_is_recorded_not_fatal(tmp_path):
    spec = sweeps.SweepSpec(tasks=("synthetic",), methods=("ekf",), include_random=False, base={**TINY, "segment_length": 5000})
    result = sweeps.run_sweep(spec, tmp_path / "res", backend="serial", show_progress=False)
    assert result.counts["failed"] == 1 and result.counts["done"] == 0
    failures = json.loads((tmp_path / "res" / "failures.json").read_text())
    assert len(failures) == 1 and "Traceback" in failures[0]["error"] and "segment_length" in failures[0]["error"]
    sweep = json.loads((tmp_path / "res" / "sweep.json").read_text())
    assert sweep["counts"]["failed"] == 1 and sweep["runs"][0]["status"] == "failed" and sweep["status"] == "finished"
    assert sweep["spec"]["tasks"] == ["synthetic"] and sweep["spec"]["base"]["segment_length"] == 5000  # the grid, recorded
    # the defaults it was made with, recorded, so that resuming the folder plans the same runs
    assert sweep["selection_defaults"] == {"ekf": ["power", 2.0]} and sweep["option_defaults"] == "refit20"
    assert sweep["image_defaults"]["scale_layers"] == "last" and sweep["image_defaults"]["subspace_dim"] == 500
    from prefekf.experiments.sweeps.recorded import recorded_image_defaults, with_recorded_defaults

    assert recorded_image_defaults(tmp_path / "res") == sweep["image_defaults"]
    resumed = with_recorded_defaults(spec, tmp_path / "res")
    assert [p.run_id for p in sweeps.plan(resumed)] == [p.run_id for p in sweeps.plan(spec)] == [r["run_id"] for r in sweep["runs"]]
    assert not any(is_complete(p) for p in (tmp_path / "res" / "runs").rglob("*"))
    # refused before its run directory was made (README, run-directory rules): failures.json alone records it
    assert not [p for p in (tmp_path / "res" / "runs").glob("*/*") if run_status(p) is not None]


def _rows_without_timing(run_dir: Path):
    rows = json.loads((run_dir / "metrics.json").read_text())["rows"]
    return [{k: v for k, v in r.items() if k not in TIMING_COLUMNS} for r in rows]


@pytest.mark.slow
def test_sweep_killed_mid_way_resumes_each_run_once_with_identical_results(tmp_path):
    cache = tmp_path / "jax-cache"  # shared compilation cache: later runs compile (almost) nothing
    env = {**os.environ, "PREFEKF_CACHE_DIR": str(tmp_path / "cache"), "MPLBACKEND": "Agg"}

    def cmd(out):
        return [sys.executable, "-m", "prefekf.cli", "sweep", "--tasks", "synthetic", "--seeds", "0", "1", "--methods", "ekf",
                *TINY_FLAGS, "--backend", "serial", "--quiet", "--jax-cache", str(cache), "--out", str(out)]

    ref, out = tmp_path / "ref", tmp_path / "res"
    done = subprocess.run(cmd(ref), env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    planned = sweeps.plan(sweeps.SweepSpec(tasks=("synthetic",), seeds=(0, 1), methods=("ekf",), base=TINY))
    assert len(planned) == 4 and all(is_complete(ref / "runs" / p.run_id) for p in planned)

    proc = subprocess.Popen(cmd(out), env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 240
    try:
        while time.monotonic() < deadline:
            if any(is_complete(out / "runs" / p.run_id) for p in planned) and \
                    any(run_status(out / "runs" / p.run_id) == "running" for p in planned):
                break
            assert proc.poll() is None, proc.stderr.read()[-3000:]
            time.sleep(0.05)
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.kill()
        proc.wait()
    complete = [p for p in planned if is_complete(out / "runs" / p.run_id)]
    assert 1 <= len(complete) < len(planned)
    stamps = {p.run_id: (out / "runs" / p.run_id / "metrics.json").stat().st_mtime_ns for p in complete}
    started = [p for p in planned if run_status(out / "runs" / p.run_id) in ("running", "failed")]
    # A leftover of the earlier write-then-rename layout beside a run: cleaned, never reported as a run.
    todo = [p for p in planned if p not in complete]
    partial = (out / "runs" / todo[0].run_id).parent / f".{todo[0].run_id.split('/')[1]}.partial-abc123"
    partial.mkdir(parents=True)
    (partial / "metrics.json").write_text("{")

    again = subprocess.run(cmd(out), env=env, capture_output=True, text=True, timeout=300)
    assert again.returncode == 0, again.stderr[-3000:]
    sweep = json.loads((out / "sweep.json").read_text())
    assert sweep["counts"]["skipped"] == len(complete) and sweep["counts"]["done"] == len(planned) - len(complete)
    assert sweep["counts"]["resumed"] == len(started) and sweep["counts"]["failed"] == 0 and sweep["status"] == "finished"
    assert not partial.exists()
    for p in complete:  # not run again
        assert (out / "runs" / p.run_id / "metrics.json").stat().st_mtime_ns == stamps[p.run_id]
    entries = sorted(q.name for q in (out / "runs" / "synthetic").iterdir())
    assert entries == sorted(p.run_id.split("/")[1] for p in planned)  # each run exactly once, nothing left over
    for p in planned:
        d = out / "runs" / p.run_id
        assert all((d / f).is_file() for f in FINAL_FILES)
        assert _rows_without_timing(d) == _rows_without_timing(ref / "runs" / p.run_id), p.run_id


@pytest.mark.slow
@pytest.mark.filterwarnings("ignore:os.fork:RuntimeWarning")  # Ray starts its processes with fork + exec
def test_tiny_preset_on_local_ray_then_report(tmp_path, monkeypatch):
    from prefekf.data.datasets import generate_builtin

    monkeypatch.setenv("PREFEKF_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.setenv("MPLBACKEND", "Agg")
    second = generate_builtin("synthetic", seed=1, cache_dir=tmp_path / "cache")  # a second task, as a D4RL file
    out = tmp_path / "res"
    args = ["sweep", "--preset", "main", "--tasks", "synthetic", str(second), "--seeds", "0", "--methods", "ekf", "ensemble",
            "--budget", "2", "--pool-size", "150", "--test-size", "80", "--subspace-dim", "10", "--num-samples", "8",
            "--segment-length", "10", "--option", "update_steps=10", "warmup_steps=30", "--quiet", "--out", str(out)]
    res = _cli([*args, "--backend", "ray", "--num-cpus", "2", "--jax-cache", str(tmp_path / "jax-cache")])
    assert res.exit_code == 0, res.output
    sweep = json.loads((out / "sweep.json").read_text())
    assert sweep["backend"] == "ray" and sweep["ray_address"] and sweep["name"] == "main"
    assert sweep["counts"] == {"planned": 8, "done": 8, "skipped": 0, "failed": 0, "resumed": 0}
    assert not (out / "failures.json").exists()
    run_dirs = [d for d in (out / "runs").glob("*/*") if is_complete(d)]
    assert len(run_dirs) == 8 and {d.parent.name for d in run_dirs} == {"synthetic", "synthetic-seed1"}

    again = _cli([*args, "--backend", "serial"])  # the same sweep again: everything is complete
    assert again.exit_code == 0, again.output
    assert json.loads((out / "sweep.json").read_text())["counts"]["skipped"] == 8

    res = _cli(["report", str(out), "--n-resamples", "2000"])
    assert res.exit_code == 0, res.output
    report = (out / "report.md").read_text()
    assert "8 complete runs" in report and "main" in report and "## Statistical tests" in report
    for name in ("loglik_curves", "loglik_per_task", "runtime", "calibration", "reliability"):
        png = out / "figures" / f"{name}.png"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 5000, name
        assert f"figures/{name}.png" in report
        with open(out / "figures" / f"{name}.csv") as f:
            assert len(list(csv.DictReader(f))) > 0, name
    for skipped in ("scaling_m.png", "scaling_params.png", "subspace_ablation.png"):
        assert skipped in report and not (out / "figures" / skipped).exists()  # noted, not drawn
    with open(out / "figures" / "loglik_curves.csv") as f:
        curves = list(csv.DictReader(f))
    assert len(curves) == 4 * 3 and all(int(r["n"]) == 2 for r in curves)  # 4 groups × steps 0..2, 2 tasks × 1 seed each
    assert all(float(r["ci_low"]) <= float(r["mean"]) <= float(r["ci_high"]) for r in curves)
    with open(out / "tables" / "stats.csv") as f:
        stats = list(csv.DictReader(f))
    tests = {r["test"] for r in stats}
    assert {"PreferenceEKF (A vs. R, infogain)", "DeepEnsemble (A vs. R, infogain)", "EKF vs. DeepEnsemble (infogain)"} <= tests
    assert len(stats) == 3 * 2  # each on normalised AUC and on final log-likelihood
    for r in stats:
        assert 0.0 <= float(r["p_value"]) <= 1.0 and int(r["n_a"]) == int(r["n_b"]) == 2
        assert r["effect_size"] in {"negligible", "small", "medium", "large"}
        assert float(r["ci95_lower"]) <= float(r["mean_diff"])
    with open(out / "tables" / "runtime.csv") as f:
        runtime = list(csv.DictReader(f))
    assert len(runtime) == 4 and all(float(r["total_s_mean"]) > 0 for r in runtime)
    assert {float(r["ratio_to_ekf"]) for r in runtime if r["method"] == "ekf"} == {1.0}


def test_ray_starts_runs_in_plan_order_when_some_wait_for_a_dataset(tmp_path, monkeypatch):
    # A run that waits for its dataset's preparation used to queue behind every run that
    # did not, so a sweep stopped midway held whole tasks rather than whole seeds.
    from prefekf.data.datasets import generate_builtin
    from prefekf.experiments.sweeps import execute as ex

    monkeypatch.setenv("PREFEKF_CACHE_DIR", str(tmp_path / "cache"))
    second = generate_builtin("synthetic", seed=1, cache_dir=tmp_path / "cache")  # a file: no preparation
    planned = sweeps.plan(sweeps.SweepSpec(tasks=("synthetic", str(second)), seeds=(0, 1), methods=("ekf",), base=TINY))
    monkeypatch.setattr(ex, "_generated_builtin_names", lambda: {"synthetic"})  # synthetic runs now wait for it

    def record_start(config_dict, out_dir, jax_cache):
        Path(out_dir).mkdir(parents=True)
        (Path(out_dir) / "started_ns").write_text(str(time.time_ns()))
        return {"ok": True}

    seen = []  # sweep.json as each result arrives: written after every run

    def on_result(p, res):
        sweep = json.loads((tmp_path / "res" / "sweep.json").read_text())
        seen.append((sweep["counts"]["done"], sweep["status"], dict((r["run_id"], r["status"]) for r in sweep["runs"])[p.run_id]))

    res = ex.run_jobs(planned, tmp_path / "res", {"name": "order", "grid": "", "spec": {}}, execute=record_start,
                      backend="ray", num_cpus=1, show_progress=False, on_result=on_result)
    assert res.counts["done"] == len(planned) == 8
    assert seen == [(k, "interrupted or running", "done") for k in range(1, 9)]
    started = [int((tmp_path / "res" / "runs" / p.run_id / "started_ns").read_text()) for p in planned]
    assert started == sorted(started), [p.run_id for p in planned]
