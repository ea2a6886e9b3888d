"""Bad input to `run`, `label`, `report` and `sweep --dry-run` is one line, exit 2, and
loses nothing: a refused run leaves no run directory, `label` never writes onto the data
it reads or into the run, a damaged posterior is named by its array, a network too big
for the machine is refused with the numbers before anything is allocated."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

import prefekf
from prefekf.experiments.rundir import RunDirError, RunWriter, run_status
from testkit import cli, one_line_error

S = ["--segment-length", "10", "--budget", "2", "--pool-size", "500", "--test-size", "100", "--num-samples", "8",
     "--subspace-dim", "20", "--quiet"]


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """A complete run on a D4RL file (a copy of the synthetic task's export)."""
    from prefekf.data.datasets import generate_builtin

    d = tmp_path_factory.mktemp("world")
    data = d / "data.hdf5"
    shutil.copy(generate_builtin("synthetic"), data)
    res = cli(["run", "--dataset", data, *S, "--out", d / "run"])
    assert res.exit_code == 0, res.output
    return {"dir": d, "data": data, "run": d / "run"}


# -- refused inputs leave no run directory (and a run that stopped before its first label is replaced)


@pytest.mark.parametrize("args, needle", [
    (["--dataset", "synthetic", "--hidden", "2", "--subspace-dim", "200"], "subspace_dim=200"),
    (["--dataset", "synthetic", "--pool-size", "100000000"], "pool_size"),
    (["--dataset", "synthetic", "--budget", "100000"], "budget"),
    (["--dataset", "/nonexistent/file.hdf5"], "/nonexistent/file.hdf5"),
    (["--dataset", "synthetic", "--features", "goal-relative"], "task.features='goal-relative' needs a Maze2D dataset"),
])
def test_a_refused_run_leaves_no_directory(tmp_path, args, needle):
    flags = [f for i, f in enumerate(S) if f != "--subspace-dim" and (i == 0 or S[i - 1] != "--subspace-dim")]
    out = tmp_path / "r"
    one_line_error(cli(["run", *flags, *args, "--out", out]), needle)
    assert not out.exists()


@pytest.mark.slow
def test_a_bad_hdf5_leaves_no_directory_and_the_corrected_command_runs_on_the_same_out(tmp_path, world):
    import h5py

    bad = tmp_path / "broken.hdf5"
    with h5py.File(bad, "w") as f:
        f["observations"] = np.zeros((10, 3), np.float32)
        f["actions"] = np.zeros((10, 2), np.float32)
        f["rewards"] = np.zeros(9, np.float32)
        f["terminals"] = np.zeros(10, bool)
        f["timeouts"] = np.zeros(10, bool)
    out = tmp_path / "r"
    one_line_error(cli(["run", "--dataset", bad, *S, "--out", out]), "rewards")
    assert not out.exists()
    one_line_error(cli(["run", "--dataset", world["data"], *S, "--hidden", "2", "--subspace-dim", "200", "--out", out]), "subspace_dim")
    assert not out.exists()
    with RunWriter.open(out, budget=2) as w:  # as an older prefekf left it: failed before its first label
        w.write_config(prefekf.RunConfig(dataset="synthetic").to_dict())
        w.fail("ConfigError: method.options.subspace_dim=200: exceeds the reward MLP's 13 parameters")
    res = cli(["run", "--dataset", world["data"], *S, "--hidden", "2", "--subspace-dim", "10", "--out", out])  # the corrected command
    assert res.exit_code == 0, res.output
    assert run_status(out) == "complete"


# -- prefekf label never writes onto the data it reads, nor into the run


def test_label_refuses_the_runs_own_dataset_and_its_files(world, tmp_path):
    data, run = world["data"], world["run"]
    before = data.read_bytes()
    one_line_error(cli(["label", run, "--out", data, "--overwrite"]), "is the dataset being relabelled")
    one_line_error(cli(["label", run, "--dataset", "synthetic", "--out", data, "--overwrite"]), "is the run's input dataset")
    (tmp_path / "same.hdf5").symlink_to(data)
    one_line_error(cli(["label", run, "--out", tmp_path / "same.hdf5", "--overwrite"]), "is the dataset being relabelled")
    posterior = (run / "posterior.npz").read_bytes()
    one_line_error(cli(["label", run, "--out", run / "posterior.npz", "--overwrite"]), "inside the run directory")
    one_line_error(cli(["label", run, "--out", run / "new.hdf5"]), "inside the run directory")
    assert data.read_bytes() == before and (run / "posterior.npz").read_bytes() == posterior
    other = tmp_path / "other.hdf5"
    shutil.copy(data, other)  # a dataset, not an earlier relabelled file
    one_line_error(cli(["label", run, "--out", other, "--overwrite"]), "not written by `prefekf label`")
    assert other.read_bytes() == before
    rel = tmp_path / "rel.hdf5"
    assert cli(["label", run, "--out", rel]).exit_code == 0
    res = cli(["label", run, "--out", rel, "--overwrite"])  # an earlier relabelled file is replaced
    assert res.exit_code == 0, res.output


def test_label_notices_that_the_runs_dataset_changed(world, tmp_path):
    d = tmp_path / "w"
    shutil.copytree(world["dir"], d, symlinks=True)
    run, data = d / "run", d / "data.hdf5"
    cfg = json.loads((run / "config.json").read_text())
    cfg["task"]["dataset"] = str(data)
    (run / "config.json").write_text(json.dumps(cfg))
    recorded = json.loads((run / "summary.json").read_text())["dataset"]["fingerprint"]
    assert cli(["label", run, "--out", d / "rel.hdf5"]).exit_code == 0
    shutil.copy(d / "rel.hdf5", data)  # the input replaced by a relabelled copy (other rewards)
    res = cli(["label", run, "--out", d / "rel2.hdf5"])
    one_line_error(res, f"fingerprint {recorded[:16]}… recorded")
    assert str(data) in res.output and not (d / "rel2.hdf5").exists()


# -- a damaged posterior.npz is named by its array


def _damaged(world, tmp_path, edit):
    d = tmp_path / "run"
    shutil.copytree(world["run"], d)
    with np.load(d / "posterior.npz") as z:
        arrays = {k: z[k] for k in z.files}
    edit(arrays)
    with open(d / "posterior.npz", "wb") as f:
        np.savez(f, **arrays)
    return d


def _meta(**changes):
    def edit(a):
        meta = {**json.loads(bytes(a["meta_json"]).decode()), **changes}
        a["meta_json"] = np.frombuffer(json.dumps(meta).encode(), np.uint8)
    return edit


@pytest.mark.parametrize("edit, needle", [
    (lambda a: a["state_0"].__setitem__(0, np.nan), "array 'state_0' holds 1 non-finite value"),
    (lambda a: a.__setitem__("state_2", a["state_2"][:-1]), "array 'state_2' is float32"),
    (lambda a: a.__setitem__("state_1", a["state_1"].astype(np.float64)), "array 'state_1' is float64"),
    (lambda a: a.pop("state_3"), "missing array 'state_3'"),
    (lambda a: a["normalizer_std"].__setitem__(0, 0.0), "'normalizer_std' must be positive"),
    (lambda a: a.__setitem__("normalizer_mean", a["normalizer_mean"][:2]), "array 'normalizer_mean' has shape (2,)"),
    (_meta(warmup=3), "meta_json field 'warmup' is 3; the run's config.json gives 8"),
    (_meta(obs_dim="x"), "meta_json field 'obs_dim' is 'x'"),
    (_meta(features="bogus"), "meta_json field 'features' is 'bogus'"),
    (_meta(features="goal-relative"), "'goal-relative', which makes 9 inputs, but field 'obs_dim' is"),
])
def test_a_damaged_posterior_is_refused_by_name(world, tmp_path, edit, needle):
    d = _damaged(world, tmp_path, edit)
    with pytest.raises(RunDirError, match="posterior.npz: "):
        prefekf.load_run(d)
    one_line_error(cli(["label", d, "--out", tmp_path / "rel.hdf5"]), needle)
    assert not (tmp_path / "rel.hdf5").exists()


# -- a network too big for the machine is refused with the numbers, before the data are loaded


def test_a_network_beyond_the_physical_memory_is_refused_up_front(tmp_path):
    out = tmp_path / "r"
    res = cli(["run", "--dataset", "/nonexistent/file.hdf5", "--hidden", "100000000", "--quiet", "--out", out])
    one_line_error(res, "of physical memory")
    assert "parameters" in res.output and "GB" in res.output and not out.exists()


# -- messages


def test_a_plain_file_is_named_as_a_file_not_a_missing_run_directory(tmp_path):
    f = tmp_path / "afile"
    f.write_text("x")
    one_line_error(cli(["run", "--resume", f]), "is a file, not a run directory")
    one_line_error(cli(["report", f]), "is a file, not a results directory")
    assert f.read_text() == "x"


@pytest.mark.parametrize("args, needle", [
    (["run", "--budget", "2.5"], "'--budget'"),
    (["run", "--seed", "x"], "'--seed'"),
    (["run", "--no-such-flag"], "--no-such-flag"),
    (["sweep", "--tasks", "synthetic", "--budget", "2.5", "--out", "x", "--dry-run"], "'--budget'"),
    (["label"], "run_dir"),
])
def test_flags_click_refuses_are_one_line(args, needle):
    res = cli(args)
    one_line_error(res, needle)
    assert "╭" not in res.output and "Usage:" not in res.output


def test_help_still_shows_the_usage():
    res = cli(["run", "--help"])
    assert res.exit_code == 0 and "Usage:" in res.output and "--budget" in res.output


def test_sweep_dry_run_checks_what_the_real_sweep_checks(tmp_path):
    (tmp_path / "afile").write_text("x")
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "mine.txt").write_text("keep")
    base = ["sweep", "--tasks", "synthetic", "--budget", "2", "--dry-run"]
    one_line_error(cli([*base, "--out", tmp_path / "afile"]), "exists and is not a directory")
    one_line_error(cli([*base, "--out", tmp_path / "afile" / "sub"]), "is not a directory")
    one_line_error(cli([*base, "--out", tmp_path / "full"]), "not empty and not a sweep's RESULTS_DIR")
    one_line_error(cli([*base, "--backend", "bogus", "--out", tmp_path / "new"]), "backend='bogus'")
    one_line_error(cli(["sweep", "--tasks", "/nonexistent.hdf5", "--dry-run", "--out", tmp_path / "new"]), "/nonexistent.hdf5")
    res = cli([*base, "--out", tmp_path / "new"])
    assert res.exit_code == 0 and "2 runs" in res.output and not (tmp_path / "new").exists(), res.output
