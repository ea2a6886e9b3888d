"""The answer store: one SQLite file (WAL journal) holding every answer of a session, and
beside it the journal of acknowledged answers (:mod:`prefekf.app.journal`).

Layout (format ``prefekf-annotations``, version :data:`STORE_VERSION`)::

    meta(key, value)     format, version, created, store_id, config (the learner's RunConfig
                         as JSON), dataset_fingerprint, shared_posterior, dataset
    answers(...)         one row per answer, see :data:`COLUMNS`
    PATH.journal            one line per acknowledged answer or undo (running count, chained hash)
    PATH.lock            the writer's OS lock

Rules:

- **One committed transaction per answer, written before the update.** An answer is
  acknowledged only after its row is on disk (``synchronous=FULL``), so a process killed
  at any point loses no acknowledged answer; the posterior is rebuilt from the rows.
- **Commit, then journal, then acknowledge.** After the commit the answer's line is
  appended to ``PATH.journal`` and fsync'd; only then does the acknowledgement go out. So at
  every instant the journal records at most what the store holds: a crash between the
  commit and the journal line leaves an answer that is stored but was never acknowledged
  (the next writer adds its line; a client retrying with its ``answer_id`` gets the stored
  response), and a crash inside the journal write leaves an unterminated last line that
  no acknowledgement depended on (ignored; the next writer cuts it). A healthy store is
  therefore never refused, and the other order (journal first) would let a store that
  lost the last acknowledged answer pass as one that crashed before committing it.
- **Opening checks the store against the journal.** Writers and readers alike refuse a
  store that lacks an acknowledged answer (SQLite drops a damaged WAL frame and every
  frame after it, and a count kept inside the database is lost with the rows), holds
  another answer at an acknowledged position, or has an acknowledged undo undone; the
  message names the store, the journal and the missing ``answer_id`` s. Undo keeps the
  row, so the journal's running count of inserted answers still applies. A store made
  before the journal existed gets one, made from its rows, from the first writer that
  opens it (:attr:`AnswerStore.notes` says so); a journal without its store is refused.
- **A refusal touches nothing.** A writer takes the lock, then reads and checks an
  existing store on a private copy (its file and ``-wal``): SQLite's own recovery rewrites
  ``-shm`` and a closing connection checkpoints, so the real files are opened only once
  every check — these and the caller's (:meth:`AnswerStore.claim`) — has passed.
- **Idempotent answers.** ``answer_id`` is unique; :meth:`AnswerStore.insert` refuses a
  second row with the same id (the session answers a repeat with the stored response).
- **Undo keeps the row** and sets ``undone_at``; exports and replays leave such rows out.
- **One writer.** A writer holds an exclusive OS lock (``fcntl.flock``) on ``PATH.lock``;
  a second one is refused, and the OS releases the lock when the process dies. Readers
  (``prefekf export-labels``) take no lock and read the journal before the rows, so a
  running writer's newest answer is never mistaken for a missing one.
- **Never overwrite.** A new store (and its journal) is built under a temporary name and
  linked into place only if nothing is there; an existing file that is not a readable
  store of this format (another SQLite database, a damaged file, anything else) is
  refused, untouched. The journal is only ever appended to.
"""

from __future__ import annotations

import fcntl
import os
import sqlite3
import threading
import uuid
from pathlib import Path
from typing import Any, Iterable

from .journal import AckJournal, journal_path, store_identity
from .storefile import (COLUMNS, NAMES, STORE_FORMAT, STORE_VERSION, StoreError, ack_rows, connect, inspect, now_iso, read_meta,
                        schema)

__all__ = ["StoreError", "AnswerStore", "StoreClaim", "STORE_FORMAT", "STORE_VERSION", "COLUMNS", "now_iso"]

class StoreClaim:
    """The writer's lock on a store path and, for an existing store, its meta — checked
    against its journal on a private copy. Nothing at the path has changed yet: the
    caller checks :attr:`meta` (raising to refuse, then :meth:`release`) and calls
    :meth:`open` only when it is ready to write."""

    def __init__(self, path: Path, lock_fd: int, meta: dict[str, str] | None, journal: AckJournal | None):
        self.path, self.meta, self._fd, self._journal = path, meta, lock_fd, journal

    def open(self, create_meta: dict[str, str] | None = None) -> "AnswerStore":
        """The store for writing: created with ``create_meta`` if there is none."""
        p, journal, notes = self.path, self._journal, []
        try:
            if self.meta is None:
                if create_meta is None:
                    raise StoreError(f"{p}: no such annotation store")
                identity = store_identity(AnswerStore._create(p, create_meta))
                journal = AckJournal.create(journal_path(p), identity)
            conn = connect(p, "rw")
        except BaseException:
            self.release()
            raise
        try:
            meta = read_meta(p, conn)
            conn.execute("PRAGMA journal_mode=WAL")
            conn.execute("PRAGMA synchronous=FULL")
            rows = ack_rows(p, conn)
            if journal is None:
                journal = AckJournal.create(journal_path(p), store_identity(meta), rows)
                notes.append(f"{journal.path}: created the journal of acknowledged answers from the {len(rows)} answers in "
                             f"{p.name} (the store predates it); from now on every acknowledgement is recorded there too")
            else:
                journal.verify(p, rows)
            journal.open_for_append()
            journal.append([("answer", aid, sha) for aid, sha, _ in rows[len(journal.answers):]])  # stored, never acknowledged
        except BaseException as e:
            conn.close()
            if journal is not None:
                journal.close()
            self.release()
            if isinstance(e, OSError):
                raise StoreError(f"{journal_path(p)}: cannot write the journal ({e.strerror})") from None
            raise
        store = AnswerStore(p, conn, meta, self._fd, journal)
        store.notes.extend(notes)
        self._fd = None
        return store

    def release(self) -> None:
        """Give the lock back without opening (a refusal)."""
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None


class AnswerStore:
    """An open store (see the module docstring). Thread-safe: one connection behind a lock."""

    def __init__(self, path: Path, conn: sqlite3.Connection, meta: dict[str, str], lock_fd: int | None,
                 journal: AckJournal | None = None):
        self.path, self._conn, self.meta, self._lock_fd, self._journal = path, conn, meta, lock_fd, journal
        self._mutex = threading.RLock()
        self._unacknowledged: list[tuple[str, str, str]] = []  # committed, not yet in the journal
        #: things a user should hear about the opening (e.g. a journal made for an older store)
        self.notes: list[str] = []

    # -- opening
    @classmethod
    def open(cls, path: str | os.PathLike, *, create_meta: dict[str, str] | None = None, readonly: bool = False) -> "AnswerStore":
        """Open ``path`` for writing (taking the lock; creating it with ``create_meta`` if
        it does not exist) or, with ``readonly``, for reading only (no lock)."""
        if readonly:
            return cls._open_readonly(Path(path).expanduser().absolute())
        return cls.claim(path).open(create_meta)

    @classmethod
    def claim(cls, path: str | os.PathLike) -> StoreClaim:
        """Take the writer's lock on ``path`` and read and check what is there (see
        :class:`StoreClaim`); StoreError, with nothing changed, if it cannot be used."""
        p = Path(path).expanduser().absolute()
        if p.exists() and not p.is_file():
            raise StoreError(f"{p}: exists and is not a file; choose another --store")
        if not p.parent.is_dir():
            raise StoreError(f"{p}: folder {p.parent} does not exist")
        fd = cls._lock(p)
        try:
            jp, meta, journal = journal_path(p), None, None
            if p.exists():
                meta, rows = inspect(p)
                if os.path.lexists(jp):
                    journal = AckJournal.read(jp, p, store_identity(meta))
                    journal.verify(p, rows)
            elif os.path.lexists(jp):
                raise StoreError(f"{p}: does not exist, but its journal of acknowledged answers {jp} does (the store was "
                                 "lost or moved?); restore the store, or move the journal aside to start a new one")
        except BaseException:
            os.close(fd)
            raise
        return StoreClaim(p, fd, meta, journal)

    @classmethod
    def _open_readonly(cls, p: Path) -> "AnswerStore":
        """No lock, no writes. The journal is read before the rows: a running writer
        journals an answer only after committing it, so every journaled answer is in
        the rows read afterwards."""
        if not p.is_file():
            raise StoreError(f"{p}: no such annotation store")
        jp = journal_path(p)
        try:
            acks = jp.read_bytes() if os.path.lexists(jp) else None
        except OSError as e:
            raise StoreError(f"{jp}: cannot read the journal of {p.name} ({e.strerror})") from None
        conn = connect(p, "ro")
        try:
            meta = read_meta(p, conn)
            if acks is not None:
                AckJournal.parse(acks, jp, p, store_identity(meta)).verify(p, ack_rows(p, conn))
        except BaseException:
            conn.close()
            raise
        return cls(p, conn, meta, None)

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
    def _create(p: Path, meta: dict[str, str]) -> dict[str, str]:
        """Build a new store under a temporary name and link it into place; returns its meta."""
        tmp = p.with_name(f".{p.name}.tmp-{os.getpid()}")
        for leftover in (tmp, Path(f"{tmp}-wal"), Path(f"{tmp}-shm"), Path(f"{tmp}-journal")):
            leftover.unlink(missing_ok=True)
        rows = {"format": STORE_FORMAT, "version": str(STORE_VERSION), "created": now_iso(), "store_id": uuid.uuid4().hex, **meta}
        conn = connect(tmp, "rwc")
        try:
            conn.execute("PRAGMA journal_mode=WAL")
            conn.executescript("BEGIN;\n" + schema() + "COMMIT;")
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
        return rows

    def close(self) -> None:
        with self._mutex:
            if self._conn is not None:
                self._conn.close()
                self._conn = None  # type: ignore[assignment]
            if self._journal is not None:
                self._journal.close()
                self._journal = None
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
    def insert(self, row: dict[str, Any], *, acknowledge: bool = True) -> int:
        """Commit one answer row and (unless ``acknowledge`` is False: the caller calls
        :meth:`acknowledge` itself before answering) journal it; returns its ``seq``.
        StoreError if ``answer_id`` exists."""
        names = [n for n in NAMES if n != "seq"]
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
            self._unacknowledged.append(("answer", str(row["answer_id"]), str(row["request_sha"])))
            if acknowledge:
                self.acknowledge()
            return int(cur.lastrowid)

    def mark_undone(self, seq: int, *, acknowledge: bool = True) -> None:
        """Set ``undone_at`` of answer ``seq`` (the row stays) and journal the undo."""
        with self._mutex:
            r = self._conn.execute("SELECT answer_id FROM answers WHERE seq = ? AND undone_at IS NULL", (seq,)).fetchone()
            self._update("UPDATE answers SET undone_at = ? WHERE seq = ? AND undone_at IS NULL", (now_iso(), seq))
            if r is not None:
                self._unacknowledged.append(("undo", str(r[0]), ""))
            if acknowledge:
                self.acknowledge()

    def acknowledge(self) -> None:
        """Append what was committed since the last call to the journal, fsync'd: after
        this returns the answers may be acknowledged. StoreError (the answers stay
        stored, and are journaled by the next call) if the journal cannot be written."""
        with self._mutex:
            if not self._unacknowledged or self._journal is None:
                return
            try:
                self._journal.append(self._unacknowledged)
            except OSError as e:
                raise StoreError(f"{self._journal.path}: cannot record the acknowledgement ({e.strerror}); the answer is "
                                 "stored — retry with the same answer_id") from None
            self._unacknowledged.clear()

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
