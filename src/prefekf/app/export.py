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
import os
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from .store import AnswerStore, StoreError

__all__ = ["EXPORT_FIELDS", "EXPORT_FORMATS", "export_text", "export_labels", "read_labels", "uni_rlhf_arrays"]

EXPORT_FIELDS = ("answer_id", "annotator", "posterior", "query_id", "step", "phase", "pair_index", "a_traj", "a_start", "a_len",
                 "b_traj", "b_start", "b_len", "left_slot", "answer", "label", "shown_at", "answered_at", "update_step",
                 "acq_score", "pred_prob", "test_loglik", "dataset_fingerprint", "config")
EXPORT_FORMATS = {"jsonl": "application/x-ndjson", "csv": "text/csv", "uni-rlhf": "application/octet-stream"}
_INT = ("step", "pair_index", "a_traj", "a_start", "a_len", "b_traj", "b_start", "b_len", "update_step")
_FLOAT = ("label", "acq_score", "pred_prob", "test_loglik")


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


def export_labels(store: str | os.PathLike, out: str | os.PathLike, fmt: str = "jsonl", *, annotator: str | None = None) -> int:
    """Write a store's answers to ``out`` (``jsonl``, ``csv`` or ``uni-rlhf``); returns the
    number of answers written. Reads the store without locking it (a server may run)."""
    if fmt not in EXPORT_FORMATS:
        raise StoreError(f"--format {fmt!r}: expected one of {', '.join(EXPORT_FORMATS)}")
    with AnswerStore.open(store, readonly=True) as s:
        rows = s.rows(annotator=annotator)
    p = Path(out)
    tmp = p.with_name(f".{p.name}.tmp-{os.getpid()}")
    try:
        if fmt == "uni-rlhf":
            arrays = uni_rlhf_arrays(rows, str(store))
            with open(tmp, "wb") as f:
                np.savez(f, **arrays)
            n = int(arrays["num_query"])
        else:
            tmp.write_text(export_text(rows, fmt))
            n = len(rows)
        os.replace(tmp, p)
    except OSError as e:
        tmp.unlink(missing_ok=True)
        raise StoreError(f"{p}: cannot write ({e.strerror})") from None
    return n


def _typed(row: dict[str, Any], where: str) -> dict[str, Any]:
    out = dict(row)
    try:
        for k in _INT:
            out[k] = None if out.get(k) in (None, "") else int(out[k])
        for k in _FLOAT:
            out[k] = None if out.get(k) in (None, "") else float(out[k])
        if isinstance(out.get("config"), str):
            out["config"] = json.loads(out["config"])
    except (TypeError, ValueError) as e:
        raise StoreError(f"{where}: unreadable field ({e})") from None
    missing = [k for k in ("phase", "pair_index", "answer", "a_start", "b_start", "config") if out.get(k) is None]
    if missing:
        raise StoreError(f"{where}: missing field(s) {', '.join(missing)}")
    return out


def read_labels(path: str | os.PathLike, *, annotator: str | None = None) -> tuple[list[dict[str, Any]], dict[str, str]]:
    """Rows (in their recorded order, undone ones left out) and the store's meta (for an
    export file: taken from its rows) from a store, ``.jsonl`` or ``.csv``."""
    p = Path(path)
    if not p.is_file():
        raise StoreError(f"{p}: no such labels file or store")
    if p.suffix.lower() in (".jsonl", ".csv"):
        try:
            text = p.read_text()
        except (OSError, UnicodeDecodeError) as e:
            raise StoreError(f"{p}: unreadable ({e})") from None
        if p.suffix.lower() == ".jsonl":
            raw = []
            for i, line in enumerate(text.splitlines(), 1):
                if line.strip():
                    try:
                        raw.append(json.loads(line))
                    except json.JSONDecodeError as e:
                        raise StoreError(f"{p}: line {i} is not JSON ({e})") from None
        else:
            raw = list(csv.DictReader(io.StringIO(text)))
        rows = [_typed(r, f"{p}: row {i}") for i, r in enumerate(raw, 1) if not r.get("undone_at")]
        if annotator is not None:
            rows = [r for r in rows if r.get("annotator") == annotator]
        if not rows:
            raise StoreError(f"{p}: no answers" + (f" of annotator {annotator!r}" if annotator else ""))
        first = rows[0]
        meta = {"config": json.dumps(first["config"], sort_keys=True), "dataset_fingerprint": str(first.get("dataset_fingerprint", ""))}
        return rows, meta
    with AnswerStore.open(p, readonly=True) as s:
        rows = [_typed(r, f"{p}: answer {r['seq']}") for r in s.rows(annotator=annotator)]
        meta = dict(s.meta)
    if not rows:
        raise StoreError(f"{p}: no answers" + (f" of annotator {annotator!r}" if annotator else ""))
    return rows, meta
