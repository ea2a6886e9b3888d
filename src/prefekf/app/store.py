"""The answer store: one SQLite file (WAL journal) holding every answer of a session.

Layout (format ``prefekf-annotations``, version :data:`STORE_VERSION`)::

    meta(key, value)     format, version, created, config (the learner's RunConfig as JSON),
                         dataset_fingerprint, shared_posterior, dataset
    answers(...)         one row per answer, see :data:`COLUMNS`

Rules:

- **One committed transaction per answer, written before the update.** An answer is
  acknowledged only after its row is on disk (``synchronous=FULL``), so a process killed
  at any point loses no acknowledged answer; the posterior is rebuilt from the rows.
- **Idempotent answers.** ``answer_id`` is unique; :meth:`AnswerStore.insert` refuses a
  second row with the same id (the session answers a repeat with the stored response).
- **Undo keeps the row** and sets ``undone_at``; exports and replays leave such rows out.
- **One writer.** A writer holds an exclusive OS lock (``fcntl.flock``) on ``PATH.lock``;
  a second one is refused, and the OS releases the lock when the process dies.
- **Never overwrite.** A new store is built under a temporary name and linked into place
  only if nothing is there; an existing file that is not a readable store of this format
  (another SQLite database, a damaged file, anything else) is refused, untouched.
"""

from __future__ import annotations

import fcntl
import os
import sqlite3
import threading
import time
from pathlib import Path
from typing import Any, Iterable

__all__ = ["StoreError", "AnswerStore", "STORE_FORMAT", "STORE_VERSION", "COLUMNS", "now_iso"]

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
_NAMES = [c for c, _ in COLUMNS]


class StoreError(ValueError):
    """The store cannot be used as asked; the message names the file and the way out."""


def now_iso() -> str:
    """UTC time with milliseconds, ISO 8601 (``2026-12-15T12:58:35.123Z``)."""
    t = time.time()
    return time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(t)) + f".{int(t * 1000) % 1000:03d}Z"


def _schema() -> str:
    cols = ",\n  ".join(f"{n} {t}" for n, t in COLUMNS)
    return (f"CREATE TABLE meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);\n"
            f"CREATE TABLE answers (\n  {cols}\n);\n"
            "CREATE INDEX answers_by_posterior ON answers(posterior, seq);\n")


def _connect(path: Path, mode: str) -> sqlite3.Connection:
    conn = sqlite3.connect(f"file:{path}?mode={mode}", uri=True, check_same_thread=False, isolation_level=None, timeout=30.0)
    conn.row_factory = sqlite3.Row
    return conn


def _read_meta(path: Path, conn: sqlite3.Connection) -> dict[str, str]:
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
    missing = [n for n in _NAMES if n not in have]
    if missing:
        raise StoreError(f"{path}: damaged annotation store (table answers lacks {', '.join(missing)})")
    return meta


class AnswerStore:
    """An open store (see the module docstring). Thread-safe: one connection behind a lock."""

    def __init__(self, path: Path, conn: sqlite3.Connection, meta: dict[str, str], lock_fd: int | None):
        self.path, self._conn, self.meta, self._lock_fd = path, conn, meta, lock_fd
        self._mutex = threading.RLock()

    # -- opening
    @classmethod
    def open(cls, path: str | os.PathLike, *, create_meta: dict[str, str] | None = None, readonly: bool = False) -> "AnswerStore":
        """Open ``path`` for writing (taking the lock; creating it with ``create_meta`` if
        it does not exist) or, with ``readonly``, for reading only (no lock)."""
        p = Path(path).expanduser().absolute()
        if p.exists() and not p.is_file():
            raise StoreError(f"{p}: exists and is not a file; choose another --store")
        if readonly:
            if not p.is_file():
                raise StoreError(f"{p}: no such annotation store")
            conn = _connect(p, "ro")
            return cls(p, conn, _read_meta(p, conn), None)
        if not p.parent.is_dir():
            raise StoreError(f"{p}: folder {p.parent} does not exist")
        fd = cls._lock(p)
        try:
            if not p.exists():
                if create_meta is None:
                    raise StoreError(f"{p}: no such annotation store")
                cls._create(p, create_meta)
            conn = _connect(p, "rw")
            meta = _read_meta(p, conn)
            try:
                conn.execute("PRAGMA journal_mode=WAL")
                conn.execute("PRAGMA synchronous=FULL")
                bad = conn.execute("PRAGMA quick_check").fetchone()[0]
            except sqlite3.DatabaseError as e:
                raise StoreError(f"{p}: damaged annotation store ({e}); it is left untouched") from None
            if bad != "ok":
                raise StoreError(f"{p}: damaged annotation store (integrity check: {bad}); it is left untouched")
        except BaseException:
            os.close(fd)
            raise
        return cls(p, conn, meta, fd)

    @staticmethod
    def _lock(p: Path) -> int:
        lock = p.with_name(p.name + ".lock")
        try:
            fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as e:
            raise StoreError(f"{lock}: cannot create the lock file ({e.strerror})") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            holder = os.pread(fd, 32, 0).decode(errors="replace").strip()
            os.close(fd)
            raise StoreError(f"{p}: another prefekf process{f' (pid {holder})' if holder else ''} is serving this store; "
                             "stop it or choose another --store") from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        return fd

    @staticmethod
    def _create(p: Path, meta: dict[str, str]) -> None:
        tmp = p.with_name(f".{p.name}.tmp-{os.getpid()}")
        for leftover in (tmp, Path(f"{tmp}-wal"), Path(f"{tmp}-shm"), Path(f"{tmp}-journal")):
            leftover.unlink(missing_ok=True)
        conn = _connect(tmp, "rwc")
        try:
            conn.execute("PRAGMA journal_mode=WAL")
            conn.executescript("BEGIN;\n" + _schema() + "COMMIT;")
            rows = {"format": STORE_FORMAT, "version": str(STORE_VERSION), "created": now_iso(), **meta}
            conn.execute("BEGIN")
            conn.executemany("INSERT INTO meta(key, value) VALUES (?, ?)", list(rows.items()))
            conn.execute("COMMIT")
            conn.execute("PRAGMA wal_checkpoint(TRUNCATE)")
        finally:
            conn.close()
        try:
            os.link(tmp, p)  # fails if something appeared at p meanwhile: never overwrite
        except FileExistsError:
            raise StoreError(f"{p}: appeared while the store was being created; it is left untouched") from None
        finally:
            tmp.unlink(missing_ok=True)

    def close(self) -> None:
        with self._mutex:
            if self._conn is not None:
                self._conn.close()
                self._conn = None  # type: ignore[assignment]
            if self._lock_fd is not None:
                os.close(self._lock_fd)
                self._lock_fd = None

    def __enter__(self) -> "AnswerStore":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    # -- reading
    def get(self, answer_id: str) -> dict[str, Any] | None:
        with self._mutex:
            r = self._conn.execute("SELECT * FROM answers WHERE answer_id = ?", (answer_id,)).fetchone()
        return dict(r) if r is not None else None

    def rows(self, *, posterior: str | None = None, annotator: str | None = None, include_undone: bool = False) -> list[dict[str, Any]]:
        """Answers in commit order, optionally of one posterior or annotator."""
        where, args = [], []
        if posterior is not None:
            where.append("posterior = ?")
            args.append(posterior)
        if annotator is not None:
            where.append("annotator = ?")
            args.append(annotator)
        if not include_undone:
            where.append("undone_at IS NULL")
        sql = "SELECT * FROM answers" + (f" WHERE {' AND '.join(where)}" if where else "") + " ORDER BY seq"
        with self._mutex:
            return [dict(r) for r in self._conn.execute(sql, args)]

    def posteriors(self) -> list[str]:
        with self._mutex:
            return [r[0] for r in self._conn.execute("SELECT DISTINCT posterior FROM answers ORDER BY posterior")]

    # -- writing (each call is one committed transaction)
    def insert(self, row: dict[str, Any]) -> int:
        """Commit one answer row; returns its ``seq``. StoreError if ``answer_id`` exists."""
        names = [n for n in _NAMES if n != "seq"]
        values = [row.get(n) for n in names]
        with self._mutex:
            try:
                self._conn.execute("BEGIN IMMEDIATE")
                cur = self._conn.execute(f"INSERT INTO answers({', '.join(names)}) VALUES ({', '.join('?' * len(names))})", values)
                self._conn.execute("COMMIT")
            except sqlite3.IntegrityError as e:
                self._conn.execute("ROLLBACK")
                raise StoreError(f"{self.path}: answer {row.get('answer_id')!r} is already stored ({e})") from None
            except BaseException:
                if self._conn.in_transaction:
                    self._conn.execute("ROLLBACK")
                raise
            return int(cur.lastrowid)

    def mark_undone(self, seq: int) -> None:
        self._update("UPDATE answers SET undone_at = ? WHERE seq = ? AND undone_at IS NULL", (now_iso(), seq))

    def set_test_loglik(self, seq: int, value: float | None) -> None:
        self._update("UPDATE answers SET test_loglik = ? WHERE seq = ?", (value, seq))

    def _update(self, sql: str, args: Iterable[Any]) -> None:
        with self._mutex:
            self._conn.execute("BEGIN IMMEDIATE")
            try:
                self._conn.execute(sql, tuple(args))
                self._conn.execute("COMMIT")
            except BaseException:
                self._conn.execute("ROLLBACK")
                raise

