"""The journal of acknowledged answers (``STORE.journal``): a store that lost an acknowledged
answer is refused by writers and readers, naming what is missing, with every file left
as it was; a crash at any point of an answer never makes a healthy store be refused.

A "crash image" is a copy of the store's files taken while it is open (nothing
checkpointed, ``-wal`` and ``-shm`` as a killed process leaves them); one test kills a
real process with SIGKILL instead."""

from __future__ import annotations

import hashlib
import json
import shutil
import sqlite3
import subprocess
import sys
from pathlib import Path

import pytest

from prefekf.app.store import AnswerStore, StoreError

from apphelpers import SRC

META = {"config": "{}", "dataset_fingerprint": "f", "dataset": "d", "shared_posterior": "0"}
SUFFIXES = ("", "-wal", "-shm", ".journal")


def _row(i: int, **kw):
    row = dict(answer_id=f"answer-{i:04d}", annotator="ann", posterior="ann", query_id=f"q{i}", phase="warmup", pair_index=i,
               a_traj=0, a_start=0, a_len=5, b_traj=1, b_start=10, b_len=5, left_slot="a", answer="a", screen_answer="left",
               label=1.0, step=i + 1, update_step=None, acq_score=None, pred_prob=None, shown_at="t", answered_at="t",
               undone_at=None, test_loglik=None, request_sha=f"{i:064x}", response="{}", dataset_fingerprint="f", config="{}")
    row.update(kw)
    return row


def _files(p: Path) -> dict[str, str | None]:
    """Existence and content of the store's files."""
    return {s: (hashlib.sha256(Path(f"{p}{s}").read_bytes()).hexdigest() if Path(f"{p}{s}").exists() else None) for s in SUFFIXES}


def _crash_image(store: AnswerStore, dest: Path) -> Path:
    dest.mkdir()
    for s in SUFFIXES:
        src = Path(f"{store.path}{s}")
        if src.exists():
            shutil.copyfile(src, dest / f"{store.path.name}{s}")
    return dest / store.path.name


def _flip(path: Path, offset: int, n: int = 64) -> None:
    data = bytearray(path.read_bytes())
    offset = offset % len(data)
    data[offset:offset + n] = bytes(b ^ 0xA5 for b in data[offset:offset + n])
    path.write_bytes(bytes(data))


def _five(tmp_path) -> tuple[Path, list[str]]:
    """A crash image of a store after 5 acknowledged answers."""
    (tmp_path / "live").mkdir()
    with AnswerStore.open(tmp_path / "live" / "a.db", create_meta=META) as s:
        for i in range(5):
            s.insert(_row(i))
        image = _crash_image(s, tmp_path / "image")
    assert Path(f"{image}-wal").stat().st_size > 0
    return image, [f"answer-{i:04d}" for i in range(5)]


@pytest.mark.parametrize("where", ["last frame", "first frame", "wal header"])
def test_a_damaged_wal_losing_acknowledged_answers_is_refused_untouched(tmp_path, where):
    image, ids = _five(tmp_path)
    wal = Path(f"{image}-wal")
    _flip(wal, {"last frame": -200, "first frame": 32 + 24 + 100, "wal header": 0}[where])
    before = _files(image)
    for readonly in (False, True):
        with pytest.raises(StoreError) as e:
            AnswerStore.open(image, readonly=readonly)
        msg = str(e.value)
        assert str(image) in msg and f"{image}.journal" in msg and "records 5 acknowledged answers" in msg, msg
        assert "answer-0004" in msg and "\n" not in msg
        if not readonly:
            assert _files(image) == before  # the writer's checks ran on a copy: not a byte changed
    assert _files(image)[""] == before[""] and _files(image)["-wal"] == before["-wal"]


@pytest.mark.slow
def test_the_issue_reproduction_with_sigkill(tmp_path):
    """5 acknowledged answers, the process SIGKILLed, 64 bytes flipped in the -wal: the
    next opening names the lost answer instead of showing 4 (slow: the child imports prefekf)."""
    store = tmp_path / "k.db"
    script = f"""
import os, signal, sys
sys.path.insert(0, {str(SRC)!r}); sys.path.insert(0, {str(Path(__file__).parent)!r})
from prefekf.app.store import AnswerStore
from test_journal import META, _row
s = AnswerStore.open({str(store)!r}, create_meta=META)
for i in range(5):
    s.insert(_row(i))
    print("acknowledged", i, flush=True)
os.kill(os.getpid(), signal.SIGKILL)
"""
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert proc.returncode == -9 and proc.stdout.count("acknowledged") == 5, proc.stderr
    _flip(Path(f"{store}-wal"), -300)
    with pytest.raises(StoreError, match=r"holds 4 answers but its journal .*k\.db\.journal records 5 acknowledged answers; "
                                         r"missing: 1 acknowledged answer \(answer_id answer-0004\)"):
        AnswerStore.open(store)


def test_a_crash_between_commit_and_journal_line_is_not_refused(tmp_path):
    (tmp_path / "live").mkdir()
    with AnswerStore.open(tmp_path / "live" / "a.db", create_meta=META) as s:
        s.insert(_row(0))
        s.insert(_row(1), acknowledge=False)  # committed; the process dies before the journal line
        image = _crash_image(s, tmp_path / "image")
    journal = Path(f"{image}.journal").read_bytes()
    with AnswerStore.open(image, readonly=True) as r:
        assert len(r.rows()) == 2
    with AnswerStore.open(image) as s:
        assert len(s.rows()) == 2
    after = Path(f"{image}.journal").read_bytes()
    assert after.startswith(journal) and after.count(b"\n") == journal.count(b"\n") + 1  # caught up, appended only
    assert b"answer-0001" in after[len(journal):]


def test_a_torn_last_journal_line_is_ignored_then_cut(tmp_path):
    (tmp_path / "live").mkdir()
    with AnswerStore.open(tmp_path / "live" / "a.db", create_meta=META) as s:
        for i in range(3):
            s.insert(_row(i))
        image = _crash_image(s, tmp_path / "image")
    acks = Path(f"{image}.journal")
    whole = acks.read_bytes()
    acks.write_bytes(whole + b'{"n":4,"answer_id":"answ')  # the write of a 4th line, cut off by the crash
    with AnswerStore.open(image, readonly=True) as r:
        assert len(r.rows()) == 3
    assert acks.read_bytes().endswith(b'"answ')  # a reader changes nothing
    with AnswerStore.open(image) as s:
        s.insert(_row(3))
    lines = acks.read_bytes().splitlines()
    assert acks.read_bytes().startswith(whole) and len(lines) == 5 and json.loads(lines[-1])["answer_id"] == "answer-0003"


def test_undo_keeps_the_count_and_a_lost_undo_is_refused(tmp_path):
    p = tmp_path / "a.db"
    with AnswerStore.open(p, create_meta=META) as s:
        seqs = [s.insert(_row(i)) for i in range(3)]
        s.mark_undone(seqs[1])
    with AnswerStore.open(p) as s:  # 3 rows inserted, one undone: the journal's count of rows holds
        assert len(s.rows()) == 2 and len(s.rows(include_undone=True)) == 3
    conn = sqlite3.connect(p)
    conn.execute("UPDATE answers SET undone_at = NULL")  # as if the undo's WAL frame had been dropped
    conn.commit()
    conn.close()
    with pytest.raises(StoreError, match=r"records the undo of 1 acknowledged answer \(answer_id answer-0001\)"):
        AnswerStore.open(p)
    with pytest.raises(StoreError, match="undo"):
        AnswerStore.open(p, readonly=True)


def test_a_store_made_before_the_journal_gets_one_from_its_rows(tmp_path):
    p = tmp_path / "old.db"
    with AnswerStore.open(p, create_meta=META) as s:
        for i in range(4):
            s.insert(_row(i))
    Path(f"{p}.journal").unlink()
    conn = sqlite3.connect(p)  # and no store_id: the journal is bound to the creation time instead
    conn.execute("DELETE FROM meta WHERE key = 'store_id'")
    conn.commit()
    conn.close()
    with AnswerStore.open(p, readonly=True) as r:  # a reader cannot make one, and need not
        assert len(r.rows()) == 4
    assert not Path(f"{p}.journal").exists()
    with AnswerStore.open(p) as s:
        assert len(s.notes) == 1 and "created the journal" in s.notes[0] and "4 answers" in s.notes[0]
    lines = Path(f"{p}.journal").read_text().splitlines()
    assert len(lines) == 5 and [json.loads(x)["n"] for x in lines[1:]] == [1, 2, 3, 4]
    with AnswerStore.open(p) as s:
        assert s.notes == []


def test_the_journal_is_never_overwritten_or_ignored(tmp_path):
    p = tmp_path / "a.db"
    with AnswerStore.open(p, create_meta=META) as s:
        s.insert(_row(0))
    journal = Path(f"{p}.journal").read_bytes()
    for suffix in ("", "-wal", "-shm"):
        Path(f"{p}{suffix}").unlink(missing_ok=True)  # the store is lost; its journal is still there
    with pytest.raises(StoreError, match=r"does not exist, but its journal of acknowledged answers .*a\.db\.journal does"):
        AnswerStore.open(p, create_meta=META)
    assert not p.exists() and Path(f"{p}.journal").read_bytes() == journal
    with AnswerStore.open(tmp_path / "b.db", create_meta=META):
        pass
    shutil.copyfile(f"{p}.journal", tmp_path / "b.db.journal")  # another store's journal
    with pytest.raises(StoreError, match="belongs to another store"):
        AnswerStore.open(tmp_path / "b.db")


def test_a_damaged_journal_line_is_refused_naming_it(tmp_path):
    p = tmp_path / "a.db"
    with AnswerStore.open(p, create_meta=META) as s:
        for i in range(3):
            s.insert(_row(i))
    acks = Path(f"{p}.journal")
    lines = acks.read_text().splitlines(keepends=True)
    lines[2] = lines[2].replace("answer-0001", "answer-0009")
    acks.write_text("".join(lines))
    before = _files(p)
    with pytest.raises(StoreError, match=r"line 3 of the journal of a\.db is damaged \(chained hash mismatch\)"):
        AnswerStore.open(p)
    assert _files(p) == before


def test_another_answer_at_an_acknowledged_position_is_refused(tmp_path):
    p = tmp_path / "a.db"
    with AnswerStore.open(p, create_meta=META) as s:
        s.insert(_row(0))
        s.insert(_row(1))
    conn = sqlite3.connect(p)
    conn.execute("UPDATE answers SET request_sha = ? WHERE answer_id = 'answer-0001'", ("f" * 64,))
    conn.commit()
    conn.close()
    with pytest.raises(StoreError, match=r"answer 2 is 'answer-0001', but its journal .* acknowledged 'answer-0001' there"):
        AnswerStore.open(p)
