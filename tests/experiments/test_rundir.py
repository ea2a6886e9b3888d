"""The run directory: status, atomic files, checkpoints committed by their meta file,
leftovers cleaned, format versions refused by name."""

from __future__ import annotations

import json

import numpy as np
import pytest

from prefekf.experiments.rundir import (RUN_FORMAT_VERSION, RunDirError, RunWriter, clean_leftovers, load_arrays, read_run,
                                         run_status)


def test_status_lifecycle_and_checkpoint_reuse_unchanged_leaves(tmp_path):
    d = tmp_path / "run"
    with RunWriter.open(d, budget=3) as w:
        assert run_status(d) == "running"
        big, small = np.arange(6.0), np.zeros(2)
        w.checkpoint([big, small], {"step": 0, "rows": [], "asked": []})
        first = sorted(p.name for p in (d / "checkpoint").glob("*.npy"))
        w.checkpoint([big, np.ones(2)], {"step": 1, "rows": [], "asked": [3]})  # `big` is the same object: not rewritten
        names = sorted(p.name for p in (d / "checkpoint").glob("*.npy"))
        assert "leaf0.step0.npy" in names and "leaf1.step1.npy" in names and "leaf1.step0.npy" not in names, (first, names)
        meta, leaves = w.read_checkpoint()
        assert meta["step"] == 1 and meta["asked"] == [3]
        np.testing.assert_array_equal(leaves[0], big)
        np.testing.assert_array_equal(leaves[1], np.ones(2))
        w.fail("RuntimeError: boom")
    assert run_status(d) == "failed"
    marker = json.loads((d / "prefekf-run.json").read_text())
    assert marker["error"] == "RuntimeError: boom" and marker["format_version"] == RUN_FORMAT_VERSION
    with pytest.raises(RunDirError, match="incomplete run"):
        read_run(d)


def test_leftovers_of_interrupted_writes_are_cleaned(tmp_path):
    d = tmp_path / "run"
    with RunWriter.open(d, budget=1):
        pass
    (d / ".metrics.json.tmp-999").write_text("{")
    legacy = tmp_path / ".run.partial-abc"
    legacy.mkdir()
    removed = clean_leftovers(d)
    assert not (d / ".metrics.json.tmp-999").exists() and not legacy.exists() and len(removed) == 2


def test_newer_format_and_damaged_posterior_are_refused_by_name(tmp_path):
    d = tmp_path / "run"
    with RunWriter.open(d, budget=1) as w:
        w.complete(config={"dataset": "synthetic"}, rows=[{"step": 0}], columns=["step"], summary={}, posterior={"a": np.ones(3)})
    np.testing.assert_array_equal(load_arrays(d / "posterior.npz")["a"], np.ones(3))
    data = (d / "posterior.npz").read_bytes()
    (d / "posterior.npz").write_bytes(data[: len(data) // 2])  # a kill during the final write of an older layout
    with pytest.raises(RunDirError, match="posterior.npz: damaged or truncated"):
        load_arrays(d / "posterior.npz")
    marker = json.loads((d / "prefekf-run.json").read_text())
    (d / "prefekf-run.json").write_text(json.dumps({**marker, "format_version": RUN_FORMAT_VERSION + 1}))
    with pytest.raises(RunDirError, match=f"format version {RUN_FORMAT_VERSION + 1}"):
        read_run(d)


def test_a_run_that_stopped_before_its_first_step_is_replaced_without_overwrite(tmp_path):
    """Failed (or killed) before the first checkpoint and metrics row: nothing a rerun would
    not recompute, so a new run takes the directory; with a committed step it is refused."""
    from prefekf.experiments.rundir import check_target, has_progress

    d = tmp_path / "run"
    for status in ("failed", "running"):
        with RunWriter.open(d, overwrite=True, budget=2) as w:
            w.write_config({"budget": 2})
            if status == "failed":
                w.fail("ConfigError: bad input")
        (d / "mine.txt").write_text("keep")
        assert run_status(d) == status and not has_progress(d)
        assert check_target(d) == status
        with RunWriter.open(d, budget=3) as w:
            marker = json.loads((d / "prefekf-run.json").read_text())
            assert marker["status"] == "running" and marker["budget"] == 3 and "error" not in marker
            assert not (d / "config.json").exists() and (d / "mine.txt").read_text() == "keep"
            with pytest.raises(RunDirError, match="another prefekf process"):  # a live writer is never replaced
                RunWriter.open(d, budget=3)
    with RunWriter.open(d, overwrite=True, budget=2) as w:
        w.write_metrics([{"step": 0}], ["step"])
        w.fail("KeyboardInterrupt")
    assert has_progress(d)
    with pytest.raises(RunDirError, match="incomplete run.*--resume"):
        check_target(d)
    with RunWriter.open(d, overwrite=True, budget=2) as w:
        w.checkpoint([np.zeros(2)], {"step": 0, "rows": [], "asked": []})
    with pytest.raises(RunDirError, match="--overwrite"):
        RunWriter.open(d, budget=2)


def test_a_plain_file_is_not_a_missing_run_directory(tmp_path):
    from prefekf.experiments.rundir import check_target

    f = tmp_path / "afile"
    f.write_text("x")
    with pytest.raises(RunDirError, match="is a file, not a run directory"):
        read_run(f)
    with pytest.raises(RunDirError, match="is a file, not a run directory; --resume"):
        check_target(f, resume=True)
    with pytest.raises(RunDirError, match="run directory does not exist"):
        read_run(tmp_path / "nothing")
