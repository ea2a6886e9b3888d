"""The journal of acknowledged answers: ``STORE.journal``, next to the SQLite store.

SQLite drops a damaged WAL frame and every frame after it, by design, and a count kept
in the same database is lost with the rows; so every acknowledgement is also recorded
outside it, and the store is checked against that record whenever it is opened
(docs/annotate.md, "The store").

Format (JSON lines, append-only)::

    {"format": "prefekf-acks", "version": 1, "store": ID, "chain": H0}
    {"n": 1, "answer_id": "…", "sha": "…", "chain": H1}     an acknowledged answer
    {"undo": "…", "n": 1, "chain": H2}                       an acknowledged undo

``store`` binds the journal to one store (its ``store_id``, or ``created`` for stores
made before it had one); ``n`` is the running count of answers inserted (undone ones
included: undo keeps the row); ``sha`` is the start of the answer's request hash; each
``chain`` is SHA-256 of the previous chain and the line's other fields, so a damaged or
edited line is found where it is.

Rules: a line is appended and fsync'd before the acknowledgement goes out; the file is
created complete (written under a temporary name, linked into place only if nothing is
there) and never rewritten. The one thing ever removed is an unterminated last line —
a write cut off by a crash, which no acknowledgement depended on (the newline is the
line's last byte, and the acknowledgement waits for the fsync).
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Sequence

from .storefile import StoreError

__all__ = ["JOURNAL_FORMAT", "AckJournal", "journal_path", "store_identity"]

JOURNAL_FORMAT = "prefekf-acks"
JOURNAL_VERSION = 1
_SHA_CHARS = 16


def journal_path(store: Path) -> Path:
    return store.with_name(store.name + ".journal")


def store_identity(meta: dict[str, str]) -> str:
    return meta.get("store_id") or meta.get("created", "")


def _chain(prev: str, entry: dict[str, Any]) -> str:
    body = json.dumps({k: v for k, v in entry.items() if k != "chain"}, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256((prev + "\n" + body).encode()).hexdigest()


def _first_chain(identity: str) -> str:
    return hashlib.sha256(f"{JOURNAL_FORMAT}/{identity}".encode()).hexdigest()


def _line(entry: dict[str, Any]) -> bytes:
    return (json.dumps(entry, separators=(",", ":")) + "\n").encode()


@dataclass
class AckJournal:
    """A journal as read (and, for a writer, kept open for appending)."""

    path: Path
    identity: str
    chain: str                                                  # the last line's chain
    answers: list[tuple[str, str]] = field(default_factory=list)  # (answer_id, sha) of inserted answers, in order
    undone: list[str] = field(default_factory=list)             # answer_ids whose undo was acknowledged
    complete_size: int = 0                                      # bytes up to the last newline
    torn: bool = False                                          # an unterminated last line follows
    fd: int | None = None

    # -- reading
    @classmethod
    def read(cls, path: Path, store: Path, identity: str) -> "AckJournal":
        """The journal at ``path``; StoreError (naming the line) if it is damaged or
        belongs to another store."""
        try:
            data = path.read_bytes()
        except OSError as e:
            raise StoreError(f"{path}: cannot read the journal of {store.name} ({e.strerror})") from None
        return cls.parse(data, path, store, identity)

    @classmethod
    def parse(cls, data: bytes, path: Path, store: Path, identity: str) -> "AckJournal":
        """:meth:`read` of bytes already read."""
        end = data.rfind(b"\n") + 1
        lines = data[:end].split(b"\n")[:-1]
        if not lines:
            raise StoreError(f"{path}: not a prefekf journal (no complete first line); move it aside if it is not {store.name}'s")
        j = cls(path, identity, "", complete_size=end, torn=end < len(data))
        for number, raw in enumerate(lines, 1):
            try:
                j._take(json.loads(raw), first=number == 1)
            except (ValueError, TypeError, KeyError) as e:
                raise StoreError(f"{path}: line {number} of the journal of {store.name} is damaged ({e}); nothing was changed — "
                                 "restore both files from a backup, or move the journal aside to trust the store as it is") from None
        return j

    def _take(self, entry: Any, first: bool) -> None:
        if not isinstance(entry, dict):
            raise ValueError("not a JSON object")
        if first:
            if entry.get("format") != JOURNAL_FORMAT or entry.get("version") != JOURNAL_VERSION:
                raise ValueError(f"format {entry.get('format')!r} version {entry.get('version')!r}")
            if entry.get("store") != self.identity:
                raise ValueError(f"it belongs to another store ({entry.get('store')!r}, this one is {self.identity!r})")
            if entry["chain"] != _first_chain(self.identity):
                raise ValueError("chained hash mismatch")
            self.chain = entry["chain"]
            return
        elif "answer_id" in entry:
            if entry["n"] != len(self.answers) + 1:
                raise ValueError(f"count {entry['n']!r} after {len(self.answers)}")
            self.answers.append((str(entry["answer_id"]), str(entry["sha"])))
        elif "undo" in entry:
            self.undone.append(str(entry["undo"]))
        else:
            raise ValueError("neither an answer nor an undo")
        if entry["chain"] != _chain(self.chain, entry):
            raise ValueError("chained hash mismatch")
        self.chain = entry["chain"]

    # -- the check
    def verify(self, store: Path, rows: Sequence[tuple[str, str, bool]]) -> None:
        """StoreError unless ``rows`` ((answer_id, request_sha, undone) in commit order)
        hold every acknowledged answer, in order, and every acknowledged undo."""
        where = {aid: k for k, (aid, _, _) in enumerate(rows)}
        missing = [aid for aid, _ in self.answers if aid not in where]
        if missing:
            raise StoreError(
                f"{store}: holds {len(rows)} answers but its journal {self.path} records {len(self.answers)} acknowledged "
                f"answers; missing: {_count(missing)} ({_ids(missing)}). The store lost committed transactions (a damaged or "
                f"lost {store.name}-wal?); nothing was changed — restore {store.name} from a backup, or move the journal "
                "aside to continue with what the store holds")
        for k, (aid, sha) in enumerate(self.answers):
            if rows[k][0] != aid or rows[k][1][:_SHA_CHARS] != sha:
                raise StoreError(f"{store}: answer {k + 1} is {rows[k][0]!r}, but its journal {self.path} acknowledged "
                                 f"{aid!r} there (with request hash {sha}…); nothing was changed — restore {store.name} from a backup")
        revived = [aid for aid in self.undone if aid in where and not rows[where[aid]][2]]
        if revived:
            raise StoreError(f"{store}: its journal {self.path} records the undo of {_count(revived)} ({_ids(revived)}) "
                             f"that the store has as not undone (a damaged or lost {store.name}-wal?); nothing was changed — "
                             f"restore {store.name} from a backup, or move the journal aside to continue with what the store holds")

    # -- writing
    @classmethod
    def create(cls, path: Path, identity: str, rows: Iterable[tuple[str, str, bool]] = ()) -> "AckJournal":
        """A new journal holding ``rows`` (a store's rows, for a store made before the
        journal existed), linked into place only if nothing is at ``path``."""
        j = cls(path, identity, _first_chain(identity))
        head = {"format": JOURNAL_FORMAT, "version": JOURNAL_VERSION, "store": identity, "chain": j.chain}
        data = _line(head) + b"".join(j._entry_line(aid, sha) for aid, sha, _ in rows)
        tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
        try:
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
            try:
                os.write(fd, data)
                os.fsync(fd)
            finally:
                os.close(fd)
            os.link(tmp, path)  # never over an existing journal
        except FileExistsError:
            raise StoreError(f"{path}: appeared while the journal was being created; it is left untouched") from None
        except OSError as e:
            raise StoreError(f"{path}: cannot create the journal ({e.strerror})") from None
        finally:
            tmp.unlink(missing_ok=True)
        _fsync_dir(path.parent)
        j.complete_size = len(data)
        return j

    def open_for_append(self) -> None:
        """Keep the file open for appending; an unterminated last line (a write cut off by
        a crash, never acknowledged) is cut first."""
        try:
            self.fd = os.open(self.path, os.O_WRONLY | os.O_APPEND)
            if self.torn:
                os.ftruncate(self.fd, self.complete_size)
                os.fsync(self.fd)
                self.torn = False
        except OSError as e:
            raise StoreError(f"{self.path}: cannot open the journal for appending ({e.strerror})") from None

    def _entry_line(self, answer_id: str, sha: str) -> bytes:
        entry = {"n": len(self.answers) + 1, "answer_id": answer_id, "sha": sha[:_SHA_CHARS]}
        entry["chain"] = self.chain = _chain(self.chain, entry)
        self.answers.append((answer_id, sha[:_SHA_CHARS]))
        return _line(entry)

    def _undo_line(self, answer_id: str) -> bytes:
        entry = {"undo": answer_id, "n": len(self.answers)}
        entry["chain"] = self.chain = _chain(self.chain, entry)
        self.undone.append(answer_id)
        return _line(entry)

    def append(self, events: Sequence[tuple[str, str, str]]) -> None:
        """Append ``events`` (("answer", answer_id, request_sha) or ("undo", answer_id, ""))
        in one write, then fsync: the acknowledgement may go out after this returns."""
        if not events:
            return
        chain, n_answers, n_undone = self.chain, len(self.answers), len(self.undone)
        data = b"".join(self._entry_line(a, s) if kind == "answer" else self._undo_line(a) for kind, a, s in events)
        try:
            assert self.fd is not None, "the journal is not open for appending"
            if self.torn:
                os.ftruncate(self.fd, self.complete_size)
                self.torn = False
            written = os.write(self.fd, data)
            if written != len(data):
                raise OSError(28, f"short write ({written} of {len(data)} bytes)")
            os.fsync(self.fd)
        except OSError:
            self.chain, self.answers[n_answers:], self.undone[n_undone:] = chain, [], []
            self._cut_back()
            raise
        self.complete_size += len(data)

    def _cut_back(self) -> None:
        """After a failed append: drop the partial bytes, so the next append continues
        from a complete line (the events stay pending and are written again)."""
        try:
            os.ftruncate(self.fd, self.complete_size)
        except OSError:
            self.torn = True

    def close(self) -> None:
        if self.fd is not None:
            os.close(self.fd)
            self.fd = None


def _count(ids: list[str]) -> str:
    return f"{len(ids)} acknowledged answer{'s' if len(ids) != 1 else ''}"


def _ids(ids: list[str], shown: int = 5) -> str:
    text = ", ".join(ids[:shown])
    return f"answer_id {text}" + (f" and {len(ids) - shown} more" if len(ids) > shown else "")


def _fsync_dir(folder: Path) -> None:
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)
