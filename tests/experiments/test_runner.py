"""Runs survive interruption: a run killed with SIGKILL at any point resumes to the same
final metrics as an uninterrupted one; resuming checks the config; results load back."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import pytest

import prefekf
from prefekf.experiments.rundir import json_safe, read_run, run_status

TIMING = ("update_s", "acquire_s", "eval_s")
FLAGS = ["--dataset", "synthetic", "--segment-length", "10", "--budget", "10", "--pool-size", "600", "--test-size", "200",
         "--num-samples", "8", "--subspace-dim", "20", "--quiet"]


def _rows(run_dir):
    return [{k: v for k, v in r.items() if k not in TIMING} for r in json.loads((run_dir / "metrics.json").read_text())["rows"]]


def _step(run_dir):
    try:
        return json.loads((run_dir / "prefekf-run.json").read_text()).get("step")
    except (OSError, ValueError):
        return None


@pytest.mark.slow
def test_sigkill_at_any_point_resumes_to_the_same_final_metrics(tmp_path):
    env = {**os.environ, "PREFEKF_CACHE_DIR": str(tmp_path / "cache"), "MPLBACKEND": "Agg",
           "JAX_COMPILATION_CACHE_DIR": str(tmp_path / "jax-cache")}
    base = [sys.executable, "-m", "prefekf.cli", "run", *FLAGS]
    ref = tmp_path / "ref"
    done = subprocess.run([*base, "--out", str(ref)], env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    for kill_at in (None, 1, 7):  # None: as soon as the directory exists (before the first label)
        out = tmp_path / f"killed-{kill_at}"
        proc = subprocess.Popen([*base, "--out", str(out)], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        deadline = time.monotonic() + 240
        try:
            while time.monotonic() < deadline and proc.poll() is None:
                step = _step(out)
                if (kill_at is None and (out / "config.json").is_file()) or (step is not None and step >= (kill_at or 0)):
                    break
                time.sleep(0.005)
            os.kill(proc.pid, signal.SIGKILL)
        finally:
            proc.kill()
            proc.wait()
        assert run_status(out) == "running", (kill_at, proc.stderr.read()[-2000:])
        again = subprocess.run([*base[:4], "--resume", str(out), "--quiet"], env=env, capture_output=True, text=True, timeout=300)
        assert again.returncode == 0, again.stderr[-3000:]
        assert run_status(out) == "complete"
        assert _rows(out) == _rows(ref), kill_at
        summary = read_run(out).summary
        assert summary["asked"] == read_run(ref).summary["asked"]


@pytest.mark.parametrize(("scoring", "groups", "refit"), [
    # the fast loop keeps the case that covers the most (amortised scoring, a re-fit at the cut)
    pytest.param("exact", 4, 0, marks=pytest.mark.slow), pytest.param("amortised", 4, 0, marks=pytest.mark.slow),
    pytest.param("amortised", 8, 0, marks=pytest.mark.slow), ("amortised", 4, 2)])
def test_resume_in_process_equals_uninterrupted(tmp_path, scoring, groups, refit):
    """The checkpoint after step k restores the exact state (with amortised scoring, the
    scoring cache too): continuing from it gives the same rows as running through (the
    in-process twin of the SIGKILL test). Eight groups of one draw: a refreshed group was
    scored by a one-model pass, which rounds differently from the first pass over all M,
    so the rebuilt cache must rescore it on its own. Re-fitting every 2 labels: the cut
    falls right after a re-fit, so the resumed pass must still see the subspace change."""
    opts = {"method.options.refit_every": refit, "method.options.refit_steps": 40} if refit else {}
    cfg = prefekf.RunConfig(dataset="synthetic", segment_length=10, budget=4, pool_size=300, test_size=100, num_samples=8,
                            subspace_dim=10, scoring=scoring, refresh_groups=groups, **opts)
    full = prefekf.run(cfg, tmp_path / "full")

    class Stop(Exception):
        pass

    def stop_after_two(row):
        if row["step"] == 2:
            raise Stop

    with pytest.raises(Stop):
        prefekf.run(cfg, tmp_path / "cut", on_step=stop_after_two)
    assert run_status(tmp_path / "cut") == "failed"
    with pytest.raises(prefekf.ConfigError, match="another config"):
        prefekf.run(cfg.replace(budget=5), tmp_path / "cut", resume=True)
    resumed = prefekf.run(cfg, tmp_path / "cut", resume=True)
    strip = lambda rows: json_safe([{k: v for k, v in r.items() if k not in TIMING} for r in rows])  # noqa: E731
    assert strip(resumed.rows) == strip(full.rows)
    assert resumed.summary["timing"]["resumed_at_step"] == 2
