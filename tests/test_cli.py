"""The command line: what a run writes, and every refusal of the trust issue — nothing the
tool did not create is touched, every bad input is one line naming the file, field or flag
(exit 2), and the target is checked before any computation."""

from __future__ import annotations

import errno
import json

import jax
import numpy as np
import pytest

import prefekf
from prefekf.experiments.rundir import RunWriter, run_status
from testkit import cli, one_line_error

S = ["--dataset", "synthetic", "--segment-length", "10", "--budget", "2", "--pool-size", "500", "--test-size", "100",
     "--num-samples", "8", "--subspace-dim", "20", "--quiet"]




def test_run_writes_a_complete_run_directory_that_loads_back(tmp_path):
    out = tmp_path / "run"
    res = cli(["run", *S, "--out", out])
    assert res.exit_code == 0, res.output
    for name in ("prefekf-run.json", "config.json", "metrics.json", "metrics.csv", "summary.json", "posterior.npz", "metrics.png"):
        assert (out / name).is_file(), name
    marker = json.loads((out / "prefekf-run.json").read_text())
    assert marker["status"] == "complete" and marker["format_version"] == 2 and marker["step"] == 2
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["budget"] == 2 and cfg["method"]["name"] == "ekf" and cfg["resolved"]["pool_size"] == 500
    assert cfg["resolved"]["method"]["n_linearize"] == 5  # the method's full config is recorded
    rows = json.loads((out / "metrics.json").read_text())["rows"]
    assert [r["step"] for r in rows] == [0, 1, 2]
    assert not (out / "checkpoint").exists() and not list(out.glob(".*tmp-*"))
    run = prefekf.load_run(out)
    assert run.config.budget == 2 and run.rows == rows
    r = run.sample_rewards(jax.random.key(1), np.zeros((7, 4), np.float32), 3)
    assert r.shape == (3, 7) and np.all(np.isfinite(r))


def test_out_never_touches_what_prefekf_did_not_create(tmp_path, monkeypatch):
    src = tmp_path / "p" / "src"
    src.mkdir(parents=True)
    (src / "a.py").write_text("x")
    monkeypatch.chdir(tmp_path / "p")
    one_line_error(cli(["run", *S, "--out", "."]), "not a prefekf run directory")
    assert (src / "a.py").read_text() == "x"
    (tmp_path / "notes.txt").write_text("keep")
    one_line_error(cli(["run", *S, "--out", tmp_path / "notes.txt"]), "not a directory")
    assert (tmp_path / "notes.txt").read_text() == "keep"
    one_line_error(cli(["run", *S, "--out", tmp_path / "notes.txt" / "run"]), "not a directory")


def test_a_finished_run_is_replaced_only_with_overwrite(tmp_path):
    out = tmp_path / "run"
    assert cli(["run", *S, "--budget", "3", "--out", out]).exit_code == 0
    (out / "my-notes.md").write_text("mine")
    before = (out / "metrics.json").read_text()
    one_line_error(cli(["run", *S, "--out", out]), "--overwrite")
    assert (out / "metrics.json").read_text() == before  # the 3-label run is intact
    res = cli(["run", *S, "--out", out, "--overwrite"])
    assert res.exit_code == 0, res.output
    assert len(json.loads((out / "metrics.json").read_text())["rows"]) == 3  # now the 2-label run
    assert (out / "my-notes.md").read_text() == "mine"  # only prefekf's files were replaced
    before = (out / "metrics.json").read_text()
    res = cli(["run", "--resume", out])
    assert res.exit_code == 0 and "already complete" in res.output, res.output
    assert (out / "metrics.json").read_text() == before


def test_incomplete_runs_are_continued_or_replaced_never_clobbered(tmp_path):
    out = tmp_path / "run"
    with RunWriter.open(out, budget=2) as w:
        w.write_config(prefekf.RunConfig(dataset="synthetic").to_dict())
        w.checkpoint([np.zeros(3)], {"step": 0, "rows": [{"step": 0}], "asked": []})  # a committed first step
        w.fail("KeyboardInterrupt")
    one_line_error(cli(["run", *S, "--out", out]), "--resume")
    one_line_error(cli(["run", "--resume", out, "--budget", "3"]), "recorded config")
    with RunWriter.open(out, overwrite=True, budget=2):  # the lock: a second writer is refused while this one runs
        one_line_error(cli(["run", *S, "--out", out, "--overwrite"]), "another prefekf process")
    assert run_status(out) == "running"


@pytest.mark.parametrize("args, needle", [
    (["--dataset", "/nonexistent/file.hdf5"], "/nonexistent/file.hdf5"),
    (["--dataset", "no-such-task"], "no-such-task"),
    (["--budget", "100000"], "budget"),
    (["--budget", "-1"], "budget"),
    (["--seed", "-1"], "seed"),
    (["--pool-size", "100000000"], "pool_size"),
    (["--acquisition", "bogus"], "acquisition"),
    (["--method", "bogus"], "bogus"),
    (["--segment-length", "5000"], "segment_length"),
    (["--hidden", "abc"], "--hidden"),
    (["--hidden", "64,,64"], "--hidden"),
    (["--hidden", "2", "--subspace-dim", "200"], "subspace_dim"),
    (["-o", "obs_var=-1"], "obs_var"),
    (["-o", "process_var=abc"], "process_var"),
    (["-o", "n_linearize=abc"], "n_linearize"),
    (["-o", "n_linearize=2.5"], "n_linearize"),
    (["-o", "num_samples=0"], "num_samples"),
    (["-o", "bogus=1"], "bogus"),
    (["-o", "=1"], "--option"),
    (["-o", "sgd.learning_rate=-1"], "learning_rate"),
])
def test_bad_input_is_one_line_before_any_computation(tmp_path, args, needle):
    base = list(S)
    for flag in args[::2]:
        if flag in base:
            i = base.index(flag)
            del base[i : i + 2]
    one_line_error(cli(["run", *base, *args, "--out", tmp_path / "r"]), needle)
    assert not (tmp_path / "r").exists()  # refused before the run directory is made


def test_os_errors_at_the_target_are_one_line(tmp_path, monkeypatch):
    import os

    real_open = os.open

    def full(path, *a, **k):
        if str(path).endswith(".prefekf-lock"):
            raise OSError(errno.ENOSPC, "No space left on device", str(path))
        return real_open(path, *a, **k)

    monkeypatch.setattr(os, "open", full)
    one_line_error(cli(["run", *S, "--out", tmp_path / "r"]), "no space left")

    def denied(path, *a, **k):
        raise PermissionError(errno.EACCES, "Permission denied", str(path))

    monkeypatch.setattr(os, "open", denied)
    one_line_error(cli(["run", *S, "--out", tmp_path / "r2"]), "permission denied")


def test_bad_hdf5_names_file_and_field(tmp_path):
    import h5py

    path = tmp_path / "broken.hdf5"
    with h5py.File(path, "w") as f:
        f["observations"] = np.zeros((10, 3), np.float32)
        f["actions"] = np.zeros((10, 2), np.float32)
        f["rewards"] = np.zeros(9, np.float32)
        f["terminals"] = np.zeros(10, bool)
        f["timeouts"] = np.zeros(10, bool)
    one_line_error(cli(["run", "--dataset", path, "--quiet", "--out", tmp_path / "r"]), "rewards")


def test_datasets_lists_builtin_tasks_and_their_cache_state(tmp_path, monkeypatch):
    monkeypatch.setenv("PREFEKF_CACHE_DIR", str(tmp_path))
    res = cli(["datasets"])
    assert res.exit_code == 0, res.output
    for name in ("halfcheetah-mixed", "hopper-mixed", "walker2d-mixed", "synthetic"):
        assert name in res.output
    assert "n/a" not in res.output and " no " in res.output and "in memory" in res.output


def test_datasets_lists_the_builtin_pixel_tasks(tmp_path, monkeypatch):
    monkeypatch.setenv("PREFEKF_CACHE_DIR", str(tmp_path))
    res = cli(["datasets"])
    assert res.exit_code == 0, res.output
    for name in ("halfcheetah-mixed-pixels", "walker2d-mixed-pixels"):
        assert name in res.output, res.output
    assert not (tmp_path / "datasets").exists() or not list((tmp_path / "datasets").glob("*pixels*"))  # listed, not rendered


def test_sweep_refusals(tmp_path):
    (tmp_path / "file").write_text("x")
    res = cli(["sweep", "--tasks", "synthetic", "--out", tmp_path / "file"])
    assert res.exit_code == 2 and "not a directory" in res.output and "Traceback" not in res.output
    for args, needle in [(["--seeds", "-1"], "seed"), (["--budget", "2.5"], "budget"), (["--grid", "budget=2.5"], "budget")]:
        res = cli(["sweep", "--tasks", "synthetic", *args, "--out", tmp_path / "res", "--dry-run"])
        assert res.exit_code == 2 and needle in res.output and "Traceback" not in res.output, (args, res.output)
    res = cli(["sweep", "--tasks", "synthetic", "--together", "--out", tmp_path / "res", "--dry-run"])  # IQL-only flag
    assert res.exit_code == 2 and "--together" in res.output and "offline-rl" in res.output and "Traceback" not in res.output


def test_the_core_commands_import_no_optional_package():
    """`pip install -e .` must be enough for `prefekf run`: importing the package and the CLI
    pulls in none of the extras' packages."""
    import subprocess
    import sys

    code = ("import sys, prefekf, prefekf.cli, prefekf.experiments.runner, prefekf.experiments.report; "
            "bad = [m for m in ('ray', 'blackjax', 'minari', 'yaml', 'fastapi', 'uvicorn', 'rliable') if m in sys.modules]; "
            "print(bad); sys.exit(1 if bad else 0)")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stdout + res.stderr


def test_a_missing_extra_is_named_in_one_line(tmp_path, monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "blackjax", None)  # as if `[mcmc]` were not installed
    flags = [f for f in S if f not in ("--subspace-dim", "20")]  # an EKF option
    one_line_error(cli(["run", *flags, "--method", "llmcmc", "--out", tmp_path / "r"]), "prefekf[mcmc]")


def test_a_run_whose_metrics_turn_non_finite_stops_failed(tmp_path, monkeypatch):
    import prefekf.learning.loop as loop

    real = loop.evaluate

    def diverged(p, y):
        out = real(p, y)
        return {**out, "test_loglik": float("nan")} if len(loop_calls) > 1 else out

    loop_calls: list = []
    monkeypatch.setattr(loop, "evaluate", lambda p, y: (loop_calls.append(1), diverged(p, y))[1])
    res = cli(["run", *S, "--out", tmp_path / "r"])
    one_line_error(res, "step 1: metric test_loglik is nan", code=1)
    marker = json.loads((tmp_path / "r" / "prefekf-run.json").read_text())
    assert marker["status"] == "failed" and "test_loglik" in marker["error"]


def test_progress_names_its_phases():
    phases = []
    prefekf.run(prefekf.RunConfig(dataset="synthetic", segment_length=10, budget=1, pool_size=300, test_size=100, num_samples=8,
                                  subspace_dim=10), on_phase=phases.append)
    assert phases[:2] == ["loading dataset", "preparing queries"] and phases[-3:] == ["compiling", "warm-up", "querying"]


@pytest.mark.slow  # a whole `prefekf run` process: the warnings filter is the process's
def test_no_third_party_warning_reaches_the_user(tmp_path):
    import subprocess
    import sys

    res = subprocess.run([sys.executable, "-m", "prefekf.cli", "run", *S, "--out", str(tmp_path / "r")], capture_output=True,
                         text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    assert "warning" not in res.stderr.lower() and "Traceback" not in res.stderr, res.stderr


def test_ekf_fidelity_options_reach_the_run_and_config_json(tmp_path):
    """Dotted method options (-o sgd.learning_rate=…), the subspace options and the input
    normalisation flag go end to end: recorded in config.json (given and resolved) and
    used by the run (the saved normaliser clips)."""
    out = tmp_path / "run"
    res = cli(["run", *S, "-o", "sgd.learning_rate=1e-2", "-o", "sgd.num_steps=60", "-o", "subspace_center=true",
               "-o", "subspace_energy=0.99", "-o", "obs_var=0.14", "-o", "obs_noise=vb", "-o", "prior_var_mode=evidence",
               "--normalize", "clip", "--normalize-clip", "1.5",
               "--out", out])
    assert res.exit_code == 0, res.output
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["method"]["options"]["sgd"] == {"learning_rate": 0.01, "num_steps": 60}
    assert cfg["method"]["options"]["subspace_center"] is True and cfg["method"]["options"]["subspace_energy"] == 0.99
    resolved = cfg["resolved"]["method"]
    assert resolved["sgd"]["learning_rate"] == 0.01 and resolved["sgd"]["momentum"] == 0.9 and resolved["obs_var"] == 0.14
    assert cfg["task"]["normalize"] == "clip" and cfg["task"]["normalize_clip"] == 1.5
    assert resolved["obs_noise"] == "vb" and resolved["prior_var_mode"] == "evidence"
    rows = json.loads((out / "metrics.json").read_text())["rows"]
    assert all(np.isfinite(r["info_obs_var"]) and r["info_obs_var"] > 0 for r in rows[1:])  # V̂ per label
    run = prefekf.load_run(out)
    assert hasattr(run.state, "noise_b")
    assert run.config.method.method_config().sgd.learning_rate == 0.01 and run.normalizer.clip == 1.5
    assert np.abs(run.normalizer(np.full((1, 4), 1e6, np.float32))).max() == 1.5
    # the defaults are recorded too: the paper's V and the tuned learning rate
    default = prefekf.RunConfig(dataset="synthetic").method.method_config()
    assert default.obs_var == 0.07 and default.sgd.learning_rate == 3e-3 and not default.subspace_center


def test_ekf_refit_option_runs_end_to_end_and_reloads(tmp_path):
    """-o refit_every / refit_steps reach the EKF: recorded in config.json, amortised
    scoring redraws its models after each re-fit (a full pass each: 1 + 2 + 2 × 1/8 passes
    over 4 labels, M = 8 in 8 groups), the label buffer is saved with the posterior and the run reloads."""
    out = tmp_path / "run"
    res = cli(["run", *S, "--budget", "4", "-o", "refit_every=2", "-o", "refit_steps=60", "--out", out])
    assert res.exit_code == 0, res.output
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["method"]["options"] == {"refit_every": 2, "refit_steps": 60, "subspace_dim": 20}
    assert cfg["resolved"]["method"]["refit_every"] == 2 and cfg["resolved"]["scoring"] == "amortised"
    summary = json.loads((out / "summary.json").read_text())
    assert summary["timing"]["scoring_passes"] == pytest.approx(3.25)
    run = prefekf.load_run(out)
    assert int(run.state.data.count) == 8 + 4 and int(run.state.since_refit) == 0  # warm-up 8 + 4 labels, 2 re-fits
    assert np.isfinite(run.final["test_loglik"])


def test_sweep_grid_over_a_nested_method_option():
    """A sweep axis over a dotted option (method_options.sgd.learning_rate) sets the nested
    field and keeps the option's other sub-fields."""
    from prefekf.experiments.sweeps.plan import plan
    from prefekf.experiments.sweeps.spec import SweepSpec

    spec = SweepSpec(tasks=("synthetic",), seeds=(0,), methods=("ekf",), acquisitions=("infogain",), include_random=False,
                     base={"budget": 2, "method_options": {"sgd": {"num_steps": 60}}},
                     grid={"method_options.sgd.learning_rate": [1e-4, 3e-3]})
    runs = plan(spec)
    got = sorted((r.config.method.method_config().sgd.learning_rate, r.config.method.method_config().sgd.num_steps) for r in runs)
    assert got == [(1e-4, 60), (3e-3, 60)]


def test_a_flag_inside_the_method_options_table_survives_option_flags(tmp_path):
    """``--subspace-dim 20 -o n_linearize=3``: the flag (a leaf of method.options) is kept
    whatever the order the settings arrive in (it used to be dropped for d = 200)."""
    for kw in ({"subspace_dim": 20, "method_options": {"n_linearize": 3}}, {"method_options": {"n_linearize": 3}, "subspace_dim": 20}):
        cfg = prefekf.RunConfig(dataset="synthetic", **kw)
        assert cfg.method.options == {"n_linearize": 3, "subspace_dim": 20}
        assert cfg.replace(**kw).method.options == {"n_linearize": 3, "subspace_dim": 20}
    out = tmp_path / "r"
    res = cli(["run", *S, "-o", "n_linearize=3", "--out", out])
    assert res.exit_code == 0, res.output
    assert json.loads((out / "config.json").read_text())["resolved"]["method"]["subspace_dim"] == 20
