"""The answer store refuses what it must and never touches a file it did not make."""

from __future__ import annotations

import sqlite3

import pytest

from prefekf.app.store import AnswerStore, StoreError

META = {"config": "{}", "dataset_fingerprint": "f", "dataset": "d", "shared_posterior": "0"}


def _row(answer_id="id-000001", **kw):
    row = dict(answer_id=answer_id, annotator="ann", posterior="ann", query_id="q", phase="warmup", pair_index=0, a_traj=0,
               a_start=0, a_len=5, b_traj=1, b_start=10, b_len=5, left_slot="a", answer="a", screen_answer="left", label=1.0,
               step=1, update_step=None, acq_score=None, pred_prob=None, shown_at="t", answered_at="t", undone_at=None,
               test_loglik=None, request_sha="sha", response="{}", dataset_fingerprint="f", config="{}")
    row.update(kw)
    return row


def test_create_reopen_and_rows(tmp_path):
    p = tmp_path / "a.db"
    with AnswerStore.open(p, create_meta=META) as s:
        seq = s.insert(_row())
        s.insert(_row("id-000002", step=2))
        s.mark_undone(seq)
        assert [r["answer_id"] for r in s.rows()] == ["id-000002"]
        assert len(s.rows(include_undone=True)) == 2
    with AnswerStore.open(p) as s:
        assert s.meta["format"] == "prefekf-annotations" and s.meta["dataset"] == "d"
        assert s.rows(include_undone=True)[0]["undone_at"] is not None
    mode = sqlite3.connect(p).execute("PRAGMA journal_mode").fetchone()[0]
    assert mode == "wal"


def test_duplicate_answer_id_is_refused_and_store_unchanged(tmp_path):
    with AnswerStore.open(tmp_path / "a.db", create_meta=META) as s:
        s.insert(_row())
        with pytest.raises(StoreError, match="already stored"):
            s.insert(_row(step=9))
        assert [r["step"] for r in s.rows()] == [1]


def test_second_writer_is_refused_but_a_reader_is_not(tmp_path):
    p = tmp_path / "a.db"
    with AnswerStore.open(p, create_meta=META) as s:
        s.insert(_row())
        with pytest.raises(StoreError, match=r"another prefekf process \(pid \d+\) is serving this store"):
            AnswerStore.open(p)
        with AnswerStore.open(p, readonly=True) as r:
            assert len(r.rows()) == 1
        s.insert(_row("id-000002"))  # the refused opener released nothing of ours
    with AnswerStore.open(p) as s:  # the lock went with the first writer
        assert len(s.rows()) == 2


@pytest.mark.parametrize("content, match", [
    (b"", "an empty file"),
    (b"this is not a database at all, just text" * 40, "not a readable SQLite database"),
    (b"SQLite format 3\x00" + b"\xff" * 4000, "not a prefekf annotation store|damaged"),
])
def test_foreign_or_damaged_files_are_refused_untouched(tmp_path, content, match):
    p = tmp_path / "x.db"
    p.write_bytes(content)
    with pytest.raises(StoreError, match=match):
        AnswerStore.open(p, create_meta=META)
    assert p.read_bytes() == content


def test_another_sqlite_database_is_refused_untouched(tmp_path):
    p = tmp_path / "other.db"
    conn = sqlite3.connect(p)
    conn.execute("CREATE TABLE users (name TEXT)")
    conn.execute("INSERT INTO users VALUES ('x')")
    conn.commit()
    conn.close()
    before = p.read_bytes()
    with pytest.raises(StoreError, match=r"not a prefekf annotation store \(an SQLite database with tables \['users'\]\)"):
        AnswerStore.open(p, create_meta=META)
    assert p.read_bytes() == before
    assert not (tmp_path / "other.db-wal").exists()


def test_a_folder_or_missing_parent_is_refused(tmp_path):
    (tmp_path / "dir.db").mkdir()
    with pytest.raises(StoreError, match="not a file"):
        AnswerStore.open(tmp_path / "dir.db", create_meta=META)
    with pytest.raises(StoreError, match="does not exist"):
        AnswerStore.open(tmp_path / "no" / "a.db", create_meta=META)
    with pytest.raises(StoreError, match="no such annotation store"):
        AnswerStore.open(tmp_path / "missing.db", readonly=True)
