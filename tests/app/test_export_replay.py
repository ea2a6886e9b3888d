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


# -- refusals: the export never replaces what it did not write, and every replayed row is checked


def _invoke(*args):
    return CliRunner().invoke(app, [str(a) for a in args], catch_exceptions=False)


def _one_line(r, needle, code=2):
    text = r.output.strip()
    assert r.exit_code == code and "Traceback" not in text and needle in text, text
    assert text.startswith("error:") and len(text.splitlines()) <= 3, text


def test_export_never_writes_onto_the_store_or_its_files(recorded, tmp_path):
    import shutil

    store, _ = recorded
    copy = tmp_path / "S.db"
    shutil.copy(store, copy)
    before = copy.read_bytes()
    _one_line(_invoke("export-labels", copy, "--out", copy), "is the store itself")
    _one_line(_invoke("export-labels", copy, "--out", copy, "--overwrite"), "is the store itself")
    (tmp_path / "link.db").symlink_to(copy)
    _one_line(_invoke("export-labels", tmp_path / "link.db", "--out", copy, "--overwrite"), "is the store itself")
    for sidecar in ("S.db-wal", "S.db-shm", "S.db-journal", "S.db.lock"):
        _one_line(_invoke("export-labels", copy, "--out", tmp_path / sidecar, "--overwrite"), "belongs to the store")
    assert copy.read_bytes() == before
    from prefekf.app import read_labels

    assert len(read_labels(copy)[0]) == len(ANSWERS)  # still a store
    assert _invoke("export-labels", copy, "--out", tmp_path / "S.db.jsonl").exit_code == 0  # a name beside it is fine


def test_export_replaces_only_an_earlier_export_of_its_format(recorded, tmp_path):
    store, _ = recorded
    out = tmp_path / "l.jsonl"
    assert _invoke("export-labels", store, "--out", out).exit_code == 0
    first = out.read_text()
    _one_line(_invoke("export-labels", store, "--out", out), "--overwrite")
    r = _invoke("export-labels", store, "--out", out, "--overwrite")
    assert r.exit_code == 0 and out.read_text() == first, r.output
    assert _invoke("export-labels", store, "--out", tmp_path / "l.csv", "--format", "csv").exit_code == 0
    assert _invoke("export-labels", store, "--out", tmp_path / "u.npz", "--format", "uni-rlhf").exit_code == 0
    assert _invoke("export-labels", store, "--out", tmp_path / "u.npz", "--format", "uni-rlhf", "--overwrite").exit_code == 0
    notes = tmp_path / "notes.txt"
    notes.write_text("mine\n")
    data = tmp_path / "data.hdf5"
    data.write_bytes(b"\x89HDF\r\n\x1a\n" + b"\0" * 64)
    for target, fmt in ((notes, "jsonl"), (tmp_path / "l.csv", "jsonl"), (out, "csv"), (data, "jsonl"), (tmp_path / "l.jsonl", "uni-rlhf")):
        before = target.read_bytes()
        _one_line(_invoke("export-labels", store, "--out", target, "--format", fmt, "--overwrite"), "not an earlier")
        assert target.read_bytes() == before
    run = tmp_path / "run"
    run.mkdir()
    (run / "prefekf-run.json").write_text("{}")
    (run / "posterior.npz").write_bytes(b"keep")
    _one_line(_invoke("export-labels", store, "--out", run / "posterior.npz", "--format", "uni-rlhf", "--overwrite"), "run directory")
    assert (run / "posterior.npz").read_bytes() == b"keep"


def test_export_annotator_ids_are_checked_and_must_have_answers(recorded, tmp_path):
    store, _ = recorded
    out = tmp_path / "x.jsonl"
    _one_line(_invoke("export-labels", store, "--out", out, "--annotator", "../x"), "annotator '../x'")
    _one_line(_invoke("export-labels", store, "--out", out, "--annotator", "bob"), "'bob' has no answers (the store has answers of: ada)")
    assert not out.exists()
    r = _invoke("export-labels", store, "--out", out, "--annotator", "ada")
    assert r.exit_code == 0 and f"{len(ANSWERS)} answers" in r.output, r.output
    _one_line(_invoke("run", "--labels", store, "--annotator", "bob", "--out", tmp_path / "r"), "'bob' has no answers")
    _one_line(_invoke("run", "--labels", out, "--annotator", "b/b", "--out", tmp_path / "r"), "annotator 'b/b'")
    assert not (tmp_path / "r").exists()


@pytest.fixture(scope="module")
def exported(recorded, tmp_path_factory):
    store, _ = recorded
    d = tmp_path_factory.mktemp("exp")
    for fmt in ("jsonl", "csv"):
        assert _invoke("export-labels", store, "--out", d / f"l.{fmt}", "--format", fmt).exit_code == 0
    return d


def _edited_jsonl(exported, tmp_path, line: int, edit):
    lines = (exported / "l.jsonl").read_text().splitlines()
    row = json.loads(lines[line - 1])
    new = edit(row)
    lines[line - 1] = new if isinstance(new, str) else json.dumps(new)
    path = tmp_path / "edited.jsonl"
    path.write_text("\n".join(lines) + "\n")
    return path


@pytest.mark.parametrize("line, edit, needle", [
    (3, lambda r: {**r, "label": float("nan")}, "line 3: field 'label' is nan"),
    (2, lambda r: "[]", "line 2: expected a JSON object, got list"),
    (4, lambda r: {**r, "answer": "banana"}, "line 4: field 'answer' is 'banana'"),
    (1, lambda r: {**r, "answer": "a", "label": 0.0}, "line 1: field 'label' is 0.0 but answer 'a' means 1.0"),
    (5, lambda r: {**r, "answer": "skip", "label": 1.0}, "line 5: field 'label' is 1.0 but answer 'skip' means no label"),
    (2, lambda r: {**r, "phase": "later"}, "line 2: field 'phase' is 'later'"),
    (6, lambda r: {**r, "pair_index": -1}, "line 6: field 'pair_index' is -1"),
    (6, lambda r: {**r, "a_start": 2.5}, "line 6: field 'a_start' is 2.5; expected an integer"),
    (6, lambda r: {**r, "b_len": 0}, "line 6: field 'b_len' is 0"),
    (6, lambda r: {**r, "pred_prob": 1.5}, "line 6: field 'pred_prob' is 1.5"),
    (6, lambda r: {**r, "acq_score": float("inf")}, "line 6: field 'acq_score' is inf"),
    (6, lambda r: {**r, "annotator": "../x", "posterior": "../x"}, "line 6: field 'annotator'"),
    (6, lambda r: {**r, "config": [1]}, "line 6: field 'config' must be an object"),
    (7, lambda r: {**r, "config": {**r["config"], "budget": 3}}, "line 7: field 'config' differs from line 1's"),
    (1, lambda r: {k: v for k, v in r.items() if k != "a_len"}, "line 1: missing field(s) a_len"),
])
def test_replayed_rows_are_checked_line_by_line(exported, tmp_path, line, edit, needle):
    path = _edited_jsonl(exported, tmp_path, line, edit)
    _one_line(_invoke("run", "--labels", path, "--out", tmp_path / "run"), needle)
    assert not (tmp_path / "run").exists()


def test_replayed_csv_rows_and_the_order_of_answers_are_checked(exported, tmp_path):
    lines = (exported / "l.csv").read_text().splitlines()
    header = lines[0].split(",")
    cells = lines[3].split(",")
    cells[header.index("label")] = "nan"
    bad = tmp_path / "bad.csv"
    bad.write_text("\n".join([*lines[:3], ",".join(cells), *lines[4:]]) + "\n")
    _one_line(_invoke("run", "--labels", bad, "--out", tmp_path / "r"), "bad.csv: line 4: field 'label' is nan")
    rows = (exported / "l.jsonl").read_text().splitlines()
    early = tmp_path / "early.jsonl"  # the first warm-up answer left out: a pool answer comes before the warm-up is done
    early.write_text("\n".join(r for r in rows[1:]) + "\n")
    _one_line(_invoke("run", "--labels", early, "--out", tmp_path / "r"), "before the warm-up")
    assert not (tmp_path / "r").exists()


def test_config_differences_name_the_flag_and_show_values_as_typed():
    from prefekf import RunConfig
    from prefekf.app.records import config_differences, learner_record

    base = RunConfig(dataset="synthetic", num_samples=8)
    diff = lambda other: config_differences(learner_record(base), learner_record(other))  # noqa: E731
    assert diff(base.replace(subspace_dim=50)) == ["--subspace-dim default (200) (store) vs 50 (now)"]
    assert diff(base.replace(subspace="random", hidden=(32, 32))) == ["--subspace default (svd) (store) vs random (now)",
                                                                       "--hidden 64,64 (store) vs 32,32 (now)"]
    assert diff(base.replace(**{"method.options.n_linearize": 3})) == ["-o n_linearize default (5) (store) vs 3 (now)"]
    assert diff(base.replace(pool_size=300)) == ["--pool-size default (store) vs 300 (now)"]
    assert diff(base) == []


def test_run_labels_names_a_changed_subspace_flag(recorded, tmp_path):
    store, _ = recorded
    _one_line(_invoke("run", "--labels", store, "--subspace-dim", "50", "--out", tmp_path / "r"), "--subspace-dim 20 (store) vs 50 (now)")


def test_the_run_fingerprint_is_the_stores():
    from prefekf.app.records import dataset_fingerprint as store_fp
    from prefekf.data.datasets import make_synthetic
    from prefekf.experiments.fingerprint import dataset_fingerprint as run_fp

    ds = make_synthetic(seed=0)
    assert run_fp(ds) == store_fp(ds)
