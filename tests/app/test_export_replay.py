"""``prefekf export-labels`` and ``prefekf run --labels``: the recorded answers leave the
store in three formats, and come back as a run directory with the live posterior."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from prefekf import load_run
from prefekf.app import posterior_digest
from prefekf.cli import app

from apphelpers import answer_all

ANSWERS = ["left", "equal", "right", "skip", "oracle", "equal", "skip", "left", "right", "oracle", "oracle", "left"]


@pytest.fixture(scope="module")
def recorded(tmp_path_factory, tiny_config, tiny_engine):
    from prefekf.app import AnnotationSession

    path = tmp_path_factory.mktemp("rec") / "labels.db"
    s = AnnotationSession(tiny_config, path, annotator="ada", engine=tiny_engine)
    answer_all(s, ANSWERS)
    q = s.next_query()
    s.answer(q.query_id, "left")
    s.undo()  # an undone answer: kept in the store, left out everywhere else
    live = s.state()
    s.close()
    return path, live


def test_export_formats(recorded, tmp_path):
    store, _ = recorded
    runner = CliRunner()
    for fmt in ("jsonl", "csv", "uni-rlhf"):
        out = tmp_path / f"labels.{fmt}"
        r = runner.invoke(app, ["export-labels", str(store), "--out", str(out), "--format", fmt])
        assert r.exit_code == 0, r.output
    rows = [json.loads(line) for line in (tmp_path / "labels.jsonl").read_text().splitlines()]
    assert len(rows) == len(ANSWERS) and [r["step"] for r in rows] == list(range(1, len(ANSWERS) + 1))
    assert {r["answer"] for r in rows} == {"a", "b", "equal", "skip"}
    assert len((tmp_path / "labels.csv").read_text().splitlines()) == len(ANSWERS) + 1
    with np.load(tmp_path / "labels.uni-rlhf") as z:
        kept = [r for r in rows if r["answer"] != "skip"]
        assert z["indices_1"].tolist() == [r["a_start"] for r in kept]
        assert z["indices_2"].tolist() == [r["b_start"] for r in kept]
        assert z["labels"].tolist() == [{"a": 0, "b": 1, "equal": -1}[r["answer"]] for r in kept]
        assert int(z["len_query"]) == 10 and int(z["num_query"]) == len(kept)


def test_export_refuses_a_foreign_file(tmp_path):
    bad = tmp_path / "notes.db"
    bad.write_text("hello")
    r = CliRunner().invoke(app, ["export-labels", str(bad), "--out", str(tmp_path / "x.jsonl")])
    assert r.exit_code == 2 and "not a prefekf annotation store" in r.output and bad.read_text() == "hello"


def test_run_labels_gives_the_live_posterior(recorded, tmp_path):
    store, live = recorded
    r = CliRunner().invoke(app, ["run", "--labels", str(store), "--out", str(tmp_path / "run")])
    assert r.exit_code == 0, r.output
    loaded = load_run(tmp_path / "run")
    assert posterior_digest(loaded.state) == live["posterior_digest"]
    updates = sum(a not in ("skip",) for a in ANSWERS[4:])
    assert [row["step"] for row in loaded.rows] == list(range(updates + 1))
    # the same test log-likelihood as the live curve at each update (skips add no row)
    live_by_n = dict((n, v) for n, v in live["curve"])
    steps_n = [4] + [i + 1 for i, a in enumerate(ANSWERS) if i >= 4 and a != "skip"]
    assert [row["test_loglik"] for row in loaded.rows] == [live_by_n[n] for n in steps_n]
    assert loaded.summary["labels"]["num_skipped"] == 2 and loaded.summary["labels"]["num_equal"] == 2


def test_run_labels_from_an_export_and_refusing_other_flags(recorded, tmp_path):
    store, live = recorded
    runner = CliRunner()
    assert runner.invoke(app, ["export-labels", str(store), "--out", str(tmp_path / "l.jsonl")]).exit_code == 0
    r = runner.invoke(app, ["run", "--labels", str(tmp_path / "l.jsonl"), "--out", str(tmp_path / "run2"), "--model-chunk", "4"])
    assert r.exit_code == 0, r.output
    assert posterior_digest(load_run(tmp_path / "run2").state) == live["posterior_digest"]
    r = runner.invoke(app, ["run", "--labels", str(store), "--out", str(tmp_path / "run3"), "--num-samples", "9"])
    assert r.exit_code == 2 and "--num-samples 8" in r.output
