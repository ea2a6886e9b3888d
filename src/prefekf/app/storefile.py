"""The annotation store's file format: the SQLite schema, reading and checking a store
file (the rules are in :mod:`prefekf.app.store` and docs/annotate.md, "The store")."""

from __future__ import annotations

import shutil
import sqlite3
import tempfile
import time
from pathlib import Path

__all__ = ["StoreError", "STORE_FORMAT", "STORE_VERSION", "COLUMNS", "NAMES", "now_iso", "schema", "connect", "read_meta",
           "ack_rows", "quick_check", "inspect"]

STORE_FORMAT = "prefekf-annotations"
STORE_VERSION = 1

#: The ``answers`` columns (name, SQL type); ``seq`` is the order answers were committed in.
COLUMNS: tuple[tuple[str, str], ...] = (
    ("seq", "INTEGER PRIMARY KEY AUTOINCREMENT"),
    ("answer_id", "TEXT NOT NULL UNIQUE"),      # client-generated id (idempotency key)
    ("annotator", "TEXT NOT NULL"),
    ("posterior", "TEXT NOT NULL"),             # the posterior it feeds: the annotator, or '*' (shared)
    ("query_id", "TEXT NOT NULL"),
    ("phase", "TEXT NOT NULL"),                 # 'warmup' | 'pool'
    ("pair_index", "INTEGER NOT NULL"),         # index into the task's warm-up pairs or pool
    ("a_traj", "INTEGER NOT NULL"), ("a_start", "INTEGER NOT NULL"), ("a_len", "INTEGER NOT NULL"),
    ("b_traj", "INTEGER NOT NULL"), ("b_start", "INTEGER NOT NULL"), ("b_len", "INTEGER NOT NULL"),
    ("left_slot", "TEXT NOT NULL"),             # which stored segment was shown on the left: 'a' | 'b'
    ("answer", "TEXT NOT NULL"),                # canonical: 'a' | 'b' (preferred segment) | 'equal' | 'skip'
    ("screen_answer", "TEXT NOT NULL"),         # as given: 'left' | 'right' | 'equal' | 'skip' (or 'a'/'b')
    ("label", "REAL"),                          # y: 1.0 (a ≻ b), 0.0, 0.5 (equal); NULL for skip
    ("step", "INTEGER NOT NULL"),               # answers of this posterior after this one (progress N)
    ("update_step", "INTEGER"),                 # row of the key schedule used by the update (NULL: none)
    ("acq_score", "REAL"),                      # acquisition score of the pair when it was chosen
    ("pred_prob", "REAL"),                      # the model's p(a ≻ b) before the answer (NULL in warm-up)
    ("shown_at", "TEXT NOT NULL"),
    ("answered_at", "TEXT NOT NULL"),
    ("undone_at", "TEXT"),
    ("test_loglik", "REAL"),                    # held-out test log-likelihood after the update (NULL: none)
    ("request_sha", "TEXT NOT NULL"),           # hash of the request body, to tell a repeat from a conflict
    ("response", "TEXT NOT NULL"),              # the JSON response a repeat is answered with
    ("dataset_fingerprint", "TEXT NOT NULL"),
    ("config", "TEXT NOT NULL"),                # the learner's config (JSON)
)
NAMES = [c for c, _ in COLUMNS]


class StoreError(ValueError):
    """The store cannot be used as asked; the message names the file and the way out."""


def now_iso() -> str:
    """UTC time with milliseconds, ISO 8601 (``2026-12-15T12:58:35.123Z``)."""
    t = time.time()
    return time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(t)) + f".{int(t * 1000) % 1000:03d}Z"


def schema() -> str:
    cols = ",\n  ".join(f"{n} {t}" for n, t in COLUMNS)
    return (f"CREATE TABLE meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);\n"
            f"CREATE TABLE answers (\n  {cols}\n);\n"
            "CREATE INDEX answers_by_posterior ON answers(posterior, seq);\n")


def connect(path: Path, mode: str) -> sqlite3.Connection:
    conn = sqlite3.connect(f"file:{path}?mode={mode}", uri=True, check_same_thread=False, isolation_level=None, timeout=30.0)
    conn.row_factory = sqlite3.Row
    return conn


def read_meta(path: Path, conn: sqlite3.Connection) -> dict[str, str]:
    """The meta table, or StoreError saying what the file is instead."""
    try:
        tables = {r[0] for r in conn.execute("SELECT name FROM sqlite_master WHERE type='table'")}
    except sqlite3.DatabaseError as e:
        raise StoreError(f"{path}: not a prefekf annotation store (not a readable SQLite database: {e}); "
                         "it is left untouched — choose another --store") from None
    if "meta" not in tables or "answers" not in tables:
        what = "an empty file" if path.stat().st_size == 0 else f"an SQLite database with tables {sorted(tables) or 'none'}"
        raise StoreError(f"{path}: not a prefekf annotation store ({what}); it is left untouched — choose another --store")
    try:
        meta = {r[0]: r[1] for r in conn.execute("SELECT key, value FROM meta")}
        if meta.get("format") != STORE_FORMAT:
            raise StoreError(f"{path}: not a prefekf annotation store (meta format {meta.get('format')!r}); "
                             "it is left untouched — choose another --store")
        version = int(meta.get("version", "0"))
        have = {r[1] for r in conn.execute("PRAGMA table_info(answers)")}
    except sqlite3.DatabaseError as e:
        raise StoreError(f"{path}: damaged annotation store ({e}); it is left untouched") from None
    if version > STORE_VERSION:
        raise StoreError(f"{path}: annotation store format version {version}; this prefekf reads versions 1–{STORE_VERSION}")
    missing = [n for n in NAMES if n not in have]
    if missing:
        raise StoreError(f"{path}: damaged annotation store (table answers lacks {', '.join(missing)})")
    return meta



def ack_rows(path: Path, conn: sqlite3.Connection) -> list[tuple[str, str, bool]]:
    """(answer_id, request_sha, undone) of every row in commit order: what the journal is checked against."""
    try:
        return [(r[0], r[1], bool(r[2])) for r in
                conn.execute("SELECT answer_id, request_sha, undone_at IS NOT NULL FROM answers ORDER BY seq")]
    except sqlite3.DatabaseError as e:
        raise StoreError(f"{path}: damaged annotation store ({e}); it is left untouched") from None


def quick_check(path: Path, conn: sqlite3.Connection) -> None:
    try:
        bad = conn.execute("PRAGMA quick_check").fetchone()[0]
    except sqlite3.DatabaseError as e:
        raise StoreError(f"{path}: damaged annotation store ({e}); it is left untouched") from None
    if bad != "ok":
        raise StoreError(f"{path}: damaged annotation store (integrity check: {bad}); it is left untouched")


def inspect(path: Path) -> tuple[dict[str, str], list[tuple[str, str, bool]]]:
    """Meta and journal rows of the store at ``path``, read from a private copy of its
    file and ``-wal``: the files at ``path`` are only read, byte for byte unchanged."""
    with tempfile.TemporaryDirectory(prefix="prefekf-store-check-") as tmp:
        copy = Path(tmp) / "store.db"
        try:
            shutil.copyfile(path, copy)
            for suffix in ("-wal", "-journal"):
                if Path(f"{path}{suffix}").is_file():
                    shutil.copyfile(f"{path}{suffix}", f"{copy}{suffix}")
        except OSError as e:
            raise StoreError(f"{path}: cannot read the store ({e.strerror})") from None
        conn = connect(copy, "rw")
        try:
            meta = read_meta(path, conn)
            quick_check(path, conn)
            return meta, ack_rows(path, conn)
        finally:
            conn.close()
