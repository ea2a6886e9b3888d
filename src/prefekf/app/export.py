"""Exporting recorded answers, and reading them back.

Formats (undone answers are always left out):

- ``jsonl``: one JSON object per answer with :data:`EXPORT_FIELDS` (``config`` as an
  object).
- ``csv``: the same columns (``config`` as a JSON string).
- ``uni-rlhf``: an ``.npz`` in Uni-RLHF's comparative-feedback layout: ``indices_1``,
  ``indices_2`` (global start rows of the two segments in the dataset file), ``labels``
  (0: the first segment is better, 1: the second, −1: about equal), ``len_query`` and
  ``num_query``; skipped pairs are left out. Only for fixed-length segments.

:func:`read_labels` reads a store, a ``.jsonl`` or a ``.csv`` back into rows (for
``prefekf run --labels``).
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import re
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from .records import ANNOTATOR_PATTERN, SessionError, check_annotator, label_of
from .store import AnswerStore, StoreError

__all__ = ["EXPORT_FIELDS", "EXPORT_FORMATS", "export_text", "export_labels", "check_export_target", "read_labels", "uni_rlhf_arrays"]

EXPORT_FIELDS = ("answer_id", "annotator", "posterior", "query_id", "step", "phase", "pair_index", "a_traj", "a_start", "a_len",
                 "b_traj", "b_start", "b_len", "left_slot", "answer", "label", "shown_at", "answered_at", "update_step",
                 "acq_score", "pred_prob", "test_loglik", "dataset_fingerprint", "config")
_UNI_RLHF_KEYS = ("indices_1", "indices_2", "labels", "len_query", "num_query")
EXPORT_FORMATS = {"jsonl": "application/x-ndjson", "csv": "text/csv", "uni-rlhf": "application/octet-stream"}
_INT = ("step", "pair_index", "a_traj", "a_start", "a_len", "b_traj", "b_start", "b_len", "update_step")
_FLOAT = ("label", "acq_score", "pred_prob", "test_loglik")
PHASES = ("warmup", "pool")
#: Stored answers: which segment was preferred (``a``/``b``), about equal, or skipped.
CANONICAL_ANSWERS = ("a", "b", "equal", "skip")


def _public(row: dict[str, Any], *, config_as_text: bool) -> dict[str, Any]:
    out = {k: row.get(k) for k in EXPORT_FIELDS}
    if not config_as_text and isinstance(out["config"], str):
        out["config"] = json.loads(out["config"])
    return out


def export_text(rows: Iterable[dict[str, Any]], fmt: str) -> str:
    """``jsonl`` or ``csv`` text of the answers that were not undone."""
    kept = [r for r in rows if r.get("undone_at") is None]
    if fmt == "jsonl":
        return "".join(json.dumps(_public(r, config_as_text=False)) + "\n" for r in kept)
    if fmt == "csv":
        buf = io.StringIO()
        w = csv.DictWriter(buf, fieldnames=list(EXPORT_FIELDS), lineterminator="\n")
        w.writeheader()
        for r in kept:
            w.writerow({k: ("" if v is None else v) for k, v in _public(r, config_as_text=True).items()})
        return buf.getvalue()
    raise ValueError(f"format {fmt!r}: expected one of {', '.join(EXPORT_FORMATS)}")


def uni_rlhf_arrays(rows: Iterable[dict[str, Any]], where: str = "labels") -> dict[str, np.ndarray]:
    """Uni-RLHF's comparative layout of the answered (not skipped, not undone) pairs."""
    kept = [r for r in rows if r.get("undone_at") is None and r["answer"] != "skip"]
    lengths = {int(r["a_len"]) for r in kept} | {int(r["b_len"]) for r in kept}
    if len(lengths) > 1:
        raise StoreError(f"{where}: uni-rlhf needs segments of one length (found {sorted(lengths)}); use jsonl or csv")
    code = {"a": 0, "b": 1, "equal": -1}
    return {"indices_1": np.asarray([r["a_start"] for r in kept], np.int64),
            "indices_2": np.asarray([r["b_start"] for r in kept], np.int64),
            "labels": np.asarray([code[r["answer"]] for r in kept], np.int64),
            "len_query": np.asarray(lengths.pop() if lengths else 0, np.int64), "num_query": np.asarray(len(kept), np.int64)}


#: Files beside a store that belong to it: SQLite's ``-wal`` / ``-shm`` / ``-journal``,
#: the writer's ``.lock`` and any other ``STORE-…`` / ``STORE.lock…`` / ``STORE.journal…``.
_SIDECAR_PREFIXES = ("-", ".lock", ".journal")
_SQLITE_MAGIC, _HDF5_MAGIC = b"SQLite format 3\x00", b"\x89HDF\r\n\x1a\n"


def _same_file(a: Path, b: Path) -> bool:
    try:
        if a.exists() and b.exists():
            return os.path.samefile(a, b)
    except OSError:
        pass
    return a.expanduser().resolve() == b.expanduser().resolve()


def _in_run_directory(p: Path) -> Path | None:
    """The run directory (marker ``prefekf-run.json``) ``p`` lies in, if any."""
    for d in p.expanduser().resolve().parents:
        if (d / "prefekf-run.json").is_file():
            return d
    return None


def _previous_export(p: Path, fmt: str) -> bool:
    """Whether ``p`` is an earlier export in ``fmt`` (or empty): a ``.jsonl`` whose first row
    has every export field, a ``.csv`` with the export header, an ``.npz`` with exactly
    Uni-RLHF's arrays. Anything else — a store, a dataset, a run's file — is not."""
    try:
        with open(p, "rb") as f:
            head = f.read(1 << 16)
    except OSError:
        return False
    if not head:
        return True
    if head.startswith(_SQLITE_MAGIC) or head.startswith(_HDF5_MAGIC):
        return False
    if fmt == "uni-rlhf":
        try:
            with np.load(p, allow_pickle=False) as z:
                return sorted(z.files) == sorted(_UNI_RLHF_KEYS)
        except Exception:
            return False
    first = head.split(b"\n", 1)[0].decode("utf-8", errors="replace").strip()
    if fmt == "csv":
        return first == ",".join(EXPORT_FIELDS)
    try:
        row = json.loads(first)
    except json.JSONDecodeError:
        return False
    return isinstance(row, dict) and set(EXPORT_FIELDS) <= set(row)


def check_export_target(store: str | os.PathLike, out: str | os.PathLike, fmt: str, *, overwrite: bool = False) -> None:
    """Refuse (StoreError naming ``out``) writing an export onto the store or a file that
    belongs to it, into a run directory, onto a directory, onto an existing file without
    ``overwrite`` — and, even with it, onto anything but an earlier export of the same
    format (docs/annotate.md, "Exports and replay"). Changes nothing."""
    s, p = Path(store).expanduser(), Path(out).expanduser()
    if _same_file(s, p):
        raise StoreError(f"--out {p}: is the store itself; write the export to another file")
    if _same_file(s.parent, p.parent) and p.name.startswith(s.name) and p.name[len(s.name):].startswith(_SIDECAR_PREFIXES):
        raise StoreError(f"--out {p}: belongs to the store {s} (its journal, lock or write-ahead log); choose another file")
    if p.is_dir():
        raise StoreError(f"--out {p}: is a directory; give a file name")
    run = _in_run_directory(p)
    if run is not None:
        raise StoreError(f"--out {p}: inside the run directory {run}; write the export elsewhere")
    if p.exists() and not overwrite:
        raise StoreError(f"--out {p}: exists; pass --overwrite to replace an earlier export (or choose another file)")
    if p.exists() and not _previous_export(p, fmt):
        raise StoreError(f"--out {p}: exists and is not an earlier {fmt} export; --overwrite replaces only those — choose "
                         "another file")


def _check_annotator_id(annotator: str) -> None:
    try:
        check_annotator(annotator)
    except SessionError as e:
        raise StoreError(f"--annotator: {e}") from None


def export_labels(store: str | os.PathLike, out: str | os.PathLike, fmt: str = "jsonl", *, annotator: str | None = None,
                  overwrite: bool = False) -> int:
    """Write a store's answers to ``out`` (``jsonl``, ``csv`` or ``uni-rlhf``); returns the
    number of answers written. Reads the store without locking it (a server may run).
    ``out`` is checked first (:func:`check_export_target`); an ``annotator`` id is checked
    as the API checks it, and one without answers is refused, naming the store's annotators."""
    if fmt not in EXPORT_FORMATS:
        raise StoreError(f"--format {fmt!r}: expected one of {', '.join(EXPORT_FORMATS)}")
    if annotator is not None:
        _check_annotator_id(annotator)
    check_export_target(store, out, fmt, overwrite=overwrite)
    with AnswerStore.open(store, readonly=True) as s:
        rows = s.rows(annotator=annotator)
        everyone = [r["annotator"] for r in s.rows(include_undone=True)] if annotator is not None and not rows else []
    if annotator is not None and not rows:
        raise _no_answers(Path(store), annotator, everyone)
    return _write_export(Path(out), rows, fmt, str(store))


def _write_export(p: Path, rows: list[dict[str, Any]], fmt: str, where: str) -> int:
    tmp = p.with_name(f".{p.name}.tmp-{os.getpid()}")
    try:
        if fmt == "uni-rlhf":
            arrays = uni_rlhf_arrays(rows, where)
            with open(tmp, "wb") as f:
                np.savez(f, **arrays)
            n = int(arrays["num_query"])
        else:
            tmp.write_text(export_text(rows, fmt))
            n = len([r for r in rows if r.get("undone_at") is None])
        os.replace(tmp, p)
    except OSError as e:
        tmp.unlink(missing_ok=True)
        raise StoreError(f"{p}: cannot write ({e.strerror})") from None
    return n


def _int(v: Any, name: str, where: str, *, minimum: int, text: bool) -> int | None:
    """An integer field ≥ ``minimum`` (JSON: an int; CSV: digits); None when absent."""
    if v is None or (text and v == ""):
        return None
    if text and isinstance(v, str) and v.strip().lstrip("-").isdigit():
        v = int(v.strip())
    if isinstance(v, bool) or not isinstance(v, int):
        raise StoreError(f"{where}: field {name!r} is {v!r}; expected an integer")
    if v < minimum:
        raise StoreError(f"{where}: field {name!r} is {v}; expected an integer >= {minimum}")
    return v


def _float(v: Any, name: str, where: str, *, text: bool) -> float | None:
    """A finite number field; None when absent."""
    if v is None or (text and v == ""):
        return None
    if text and isinstance(v, str):
        try:
            v = float(v)
        except ValueError:
            raise StoreError(f"{where}: field {name!r} is {v!r}; expected a number") from None
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise StoreError(f"{where}: field {name!r} is {v!r}; expected a number")
    if not math.isfinite(v):
        raise StoreError(f"{where}: field {name!r} is {v}; expected a finite number")
    return float(v)


def _choice(v: Any, name: str, where: str, choices: tuple[str, ...], *, required: bool = True) -> str | None:
    if v is None or v == "":
        if required:
            raise StoreError(f"{where}: missing field {name!r}")
        return None
    if v not in choices:
        raise StoreError(f"{where}: field {name!r} is {v!r}; expected one of {', '.join(choices)}")
    return str(v)


def _check_label(out: dict[str, Any], where: str) -> None:
    """``label`` is what ``answer`` means for the measurement model (a → 1, b → 0,
    equal → ½, skip → none; :func:`prefekf.app.records.label_of`)."""
    want = label_of(out["answer"])
    if out["label"] != want:
        raise StoreError(f"{where}: field 'label' is {out['label']!r} but answer {out['answer']!r} means "
                         f"{'no label' if want is None else want}")


def _typed(row: Any, where: str, *, text: bool = False) -> dict[str, Any]:
    """One answer row, checked field by field (StoreError naming ``where`` and the field);
    ``text``: every value is a string (CSV)."""
    if not isinstance(row, dict):
        raise StoreError(f"{where}: expected a JSON object, got {type(row).__name__}")
    out = dict(row)
    for k in _INT:
        out[k] = _int(row.get(k), k, where, minimum=1 if k in ("a_len", "b_len") else 0, text=text)
    for k in _FLOAT:
        out[k] = _float(row.get(k), k, where, text=text)
    out["phase"] = _choice(row.get("phase"), "phase", where, PHASES)
    out["answer"] = _choice(row.get("answer"), "answer", where, CANONICAL_ANSWERS)
    out["left_slot"] = _choice(row.get("left_slot"), "left_slot", where, ("a", "b"), required=False)
    missing = [k for k in ("pair_index", "a_start", "a_len", "b_start", "b_len") if out[k] is None]
    if missing:
        raise StoreError(f"{where}: missing field(s) {', '.join(missing)}")
    _check_label(out, where)
    if out["pred_prob"] is not None and not 0.0 <= out["pred_prob"] <= 1.0:
        raise StoreError(f"{where}: field 'pred_prob' is {out['pred_prob']}; expected a probability in [0, 1]")
    for k in ("annotator", "posterior"):
        if out.get(k) not in (None, "") and not (isinstance(out[k], str) and re.fullmatch(ANNOTATOR_PATTERN, out[k])):
            raise StoreError(f"{where}: field {k!r} is {out[k]!r}; expected 1–64 characters from A–Z a–z 0–9 _ -")
    config = out.get("config")
    if isinstance(config, str):
        try:
            config = json.loads(config)
        except json.JSONDecodeError as e:
            raise StoreError(f"{where}: field 'config' is not JSON ({e})") from None
    if not isinstance(config, dict):
        raise StoreError(f"{where}: field 'config' must be an object (the learner's settings)")
    out["config"] = config
    return out


def _same_session(rows: list[tuple[str, dict[str, Any]]]) -> None:
    """Every row of an export file has the first row's settings and dataset fingerprint."""
    first_where, first = rows[0]
    for where, r in rows[1:]:
        for k in ("config", "dataset_fingerprint"):
            if r.get(k) != first.get(k):
                raise StoreError(f"{where}: field {k!r} differs from {first_where.rsplit(': ', 1)[-1]}'s (answers of "
                                 "another session); export each store on its own")


def _file_rows(p: Path) -> list[tuple[str, Any, bool]]:
    """(where, raw row, text) of every row of a ``.jsonl`` / ``.csv`` export, with its line number."""
    try:
        text = p.read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise StoreError(f"{p}: unreadable ({e})") from None
    if p.suffix.lower() == ".csv":
        reader = csv.DictReader(io.StringIO(text))
        try:
            return [(f"{p}: line {reader.line_num}", r, True) for r in reader]
        except csv.Error as e:
            raise StoreError(f"{p}: line {reader.line_num}: not CSV ({e})") from None
    raw = []
    for i, line in enumerate(text.splitlines(), 1):
        if line.strip():
            try:
                raw.append((f"{p}: line {i}", json.loads(line), False))
            except json.JSONDecodeError as e:
                raise StoreError(f"{p}: line {i} is not JSON ({e})") from None
    return raw


def _no_answers(p: Path, annotator: str | None, annotators: Iterable[str]) -> StoreError:
    have = sorted({a for a in annotators if a})
    if annotator is None:
        return StoreError(f"{p}: no answers")
    what = "file" if p.suffix.lower() in (".jsonl", ".csv") else "store"
    listed = f"answers of: {', '.join(have)}" if have else "no answers at all"
    return StoreError(f"{p}: annotator {annotator!r} has no answers (the {what} has {listed})")


def read_labels(path: str | os.PathLike, *, annotator: str | None = None) -> tuple[list[dict[str, Any]], dict[str, str]]:
    """Rows (in their recorded order, undone ones left out) and the store's meta (for an
    export file: taken from its rows) from a store, ``.jsonl`` or ``.csv``. Every row is
    checked (:func:`_typed`); a bad one is a StoreError naming its line (or answer)."""
    p = Path(path)
    if annotator is not None:
        _check_annotator_id(annotator)
    if not p.is_file():
        raise StoreError(f"{p}: no such labels file or store")
    if p.suffix.lower() in (".jsonl", ".csv"):
        raw = _file_rows(p)
        checked = [(w, _typed(r, w, text=t)) for w, r, t in raw]
        checked = [(w, r) for w, r in checked if not r.get("undone_at")]
        mine = [(w, r) for w, r in checked if annotator is None or r.get("annotator") == annotator]
        if not mine:
            raise _no_answers(p, annotator, (r.get("annotator") for _, r in checked))
        _same_session(mine)
        rows = [r for _, r in mine]
        meta = {"config": json.dumps(rows[0]["config"], sort_keys=True), "dataset_fingerprint": str(rows[0].get("dataset_fingerprint") or "")}
        return rows, meta
    with AnswerStore.open(p, readonly=True) as s:
        rows = [_typed(r, f"{p}: answer {r['seq']}") for r in s.rows(annotator=annotator)]
        meta = dict(s.meta)
        everyone = [r["annotator"] for r in s.rows(include_undone=True)] if not rows else []
    if not rows:
        raise _no_answers(p, annotator, everyone)
    return rows, meta
