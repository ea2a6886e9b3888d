"""The run directory: the one owner of its layout, its writes, its status and its loading.

A run directory holds::

    prefekf-run.json   marker: format version, status running | complete | failed, step,
                       budget, timestamps, the error of a failed run
    config.json        every setting (nested RunConfig) plus ``resolved`` sizes
    metrics.json       {"columns": [...], "rows": [...]}, rewritten after every step
    checkpoint/        while running: the method state after the last step (one .npy per
                       state leaf, written only when it changed, and meta.json — the
                       commit point — with the rows, asked queries and timings)
    metrics.csv, summary.json, posterior.npz, metrics.png    once complete
    encoder.npz        image runs only: the frozen backbone (docs/pixels.md)

An **offline-RL run** (``prefekf offline-rl``; marker ``"kind": "offline-rl"``) has one
metrics row per evaluation, the IQL state at the last one as its checkpoint, and
``policy.npz`` instead of ``posterior.npz``. No ``kind`` means a reward-learning run
(:data:`REWARD_KIND`); readers ask for a kind, and a run resumes only as its own kind.

Safety rules (:meth:`RunWriter.open`): a directory is a run directory only if it holds
the marker (or, for runs written before the marker existed, every legacy run file).
Nothing else is ever deleted or overwritten: ``--out`` on a non-empty folder that is not a
run directory is refused, a complete run is replaced only with ``overwrite`` (and then
only the files prefekf wrote are removed), an incomplete one is continued with
``resume`` or replaced with ``overwrite`` — except one that stopped before its first
committed step (:func:`has_progress`: no checkpoint, no metrics row), which a new run
replaces without ``overwrite`` since it holds nothing a rerun would not recompute. The
target is checked (:func:`check_target`) before any computation and created and locked
(:meth:`RunWriter.open`) once the run's inputs are validated; the lock (``fcntl.flock`` on ``.prefekf-lock``) refuses a second
writer and is released by the OS when the process dies. Every file is written to a
temporary name and moved into place, so a kill leaves the previous version; leftover
temporary files are cleaned the next time the directory is opened.
"""

from __future__ import annotations

import contextlib
import csv
import fcntl
import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator, Sequence

import numpy as np

from .files import (TMP_MARK, RunDirError, json_safe, load_arrays, os_error, read_json, replace_into, save_arrays,
                    save_npy, write_json)

__all__ = [
    "RunDirError", "RunWriter", "RunFiles", "Checkpoints", "check_target", "has_progress", "RUN_FORMAT_VERSION", "MARKER", "run_status", "is_complete", "is_run_dir",
    "read_run", "iter_run_dirs", "run_kind", "REWARD_KIND", "OFFLINE_RL_KIND", "json_safe", "os_error", "write_json", "read_json", "clean_leftovers", "save_arrays", "load_arrays",
]

RUN_FORMAT_VERSION = 2
MARKER = "prefekf-run.json"
LOCK = ".prefekf-lock"
CHECKPOINT = "checkpoint"
FINAL_FILES = ("config.json", "metrics.json", "metrics.csv", "summary.json", "posterior.npz", "metrics.png")
#: What a run written before the marker existed (format version 1) holds when complete.
LEGACY_FILES = FINAL_FILES
#: Run kinds (the marker's ``kind``; absent = a reward-learning run).
REWARD_KIND = "reward"
OFFLINE_RL_KIND = "offline-rl"
_OWN = (MARKER, LOCK, CHECKPOINT, *FINAL_FILES, "policy.npz", "encoder.npz")


def run_status(path: str | os.PathLike) -> str | None:
    """``"complete"``, ``"running"``, ``"failed"`` for a run directory (``"complete"`` for a
    complete legacy one), ``None`` for anything else."""
    p = Path(path)
    if not p.is_dir():
        return None
    if (p / MARKER).is_file():
        try:
            marker = read_json(p / MARKER)
        except RunDirError:
            return "failed"
        status = marker.get("status")
        return status if status in ("running", "complete", "failed") else "failed"
    if all((p / f).is_file() for f in LEGACY_FILES):
        return "complete"
    return None


def run_kind(path: str | os.PathLike) -> str | None:
    """:data:`REWARD_KIND` or :data:`OFFLINE_RL_KIND` for a run directory (a legacy or
    unreadable marker counts as a reward-learning run), None for anything else."""
    p = Path(path)
    if run_status(p) is None:
        return None
    try:
        marker = read_json(p / MARKER) if (p / MARKER).is_file() else {}
    except RunDirError:
        marker = {}
    return str(marker.get("kind") or REWARD_KIND)


def is_complete(path: str | os.PathLike) -> bool:
    return run_status(path) == "complete"


def is_run_dir(path: str | os.PathLike) -> bool:
    return run_status(path) is not None


def clean_leftovers(path: str | os.PathLike) -> list[Path]:
    """Remove temporary files an interrupted write left in a run directory, and the
    ``.NAME.partial-*`` / ``.NAME.old-*`` siblings of the earlier write-then-rename
    layout; returns what was removed."""
    p = Path(path)
    removed: list[Path] = []
    for d in (p, p / CHECKPOINT):
        if d.is_dir():
            for left in d.glob(f".*{TMP_MARK}*"):
                left.unlink(missing_ok=True)
                removed.append(left)
    if p.parent.is_dir():
        for pattern in (f".{p.name}.partial-*", f".{p.name}.old-*"):
            for left in p.parent.glob(pattern):
                shutil.rmtree(left, ignore_errors=True)
                removed.append(left)
    return removed


@dataclass
class RunFiles:
    """A run directory's JSON files, read back."""

    path: Path
    marker: dict[str, Any]
    config: dict[str, Any]
    rows: list[dict[str, Any]]
    summary: dict[str, Any] | None


def read_run(path: str | os.PathLike, *, require_complete: bool = True) -> RunFiles:
    """Read config, metrics, summary and marker; RunDirError (naming the file) when the
    directory is not a run directory, is incomplete (with ``require_complete``), was
    written by a newer prefekf, or has unreadable files."""
    p = Path(path)
    status = run_status(p)
    if status is None:
        raise RunDirError(f"{p}: not a prefekf run directory (no {MARKER})" if p.is_dir() else _missing_dir(p))
    marker = read_json(p / MARKER) if (p / MARKER).is_file() else {"format_version": 1, "status": "complete"}
    version = marker.get("format_version")
    if not isinstance(version, int) or version > RUN_FORMAT_VERSION:
        raise RunDirError(f"{p / MARKER}: run directory format version {version!r}; this prefekf reads versions 1–{RUN_FORMAT_VERSION}")
    if require_complete and status != "complete":
        raise RunDirError(f"{p}: incomplete run (status {status}, step {marker.get('step')}/{marker.get('budget')}); "
                          f"continue it with `prefekf run --resume {p}`")
    config = read_json(p / "config.json")
    metrics = read_json(p / "metrics.json") if status == "complete" or (p / "metrics.json").is_file() else {"rows": []}
    rows = metrics.get("rows")
    if not isinstance(rows, list) or not all(isinstance(r, dict) for r in rows):
        raise RunDirError(f"{p / 'metrics.json'}: field 'rows' must be a list of objects")
    summary = read_json(p / "summary.json") if status == "complete" else None
    return RunFiles(p, marker, config, rows, summary)


def _missing_dir(p: Path, what: str = "run directory") -> str:
    """Why ``p`` (not a directory) cannot be read as a ``what``: a file there, or nothing."""
    if p.exists():
        return f"{p}: is a file, not a {what}"
    return f"{p}: {what} does not exist"


def has_progress(path: str | os.PathLike) -> bool:
    """Whether an incomplete run got as far as its first committed step: a checkpoint
    (``checkpoint/meta.json``) or a metrics row. A run that failed (or was killed) before
    that holds nothing a rerun would not recompute; :func:`check_target` lets a new run
    replace it without ``overwrite``."""
    p = Path(path)
    if (p / CHECKPOINT / "meta.json").is_file():
        return True
    if not (p / "metrics.json").is_file():
        return False
    try:
        rows = read_json(p / "metrics.json").get("rows")
    except RunDirError:
        return True  # unreadable: keep it, the user decides
    return bool(rows)


def iter_run_dirs(root: str | os.PathLike, *, kind: str | None = REWARD_KIND) -> Iterable[Path]:
    """Complete run directories of ``kind`` (None: any) under ``root`` (any depth, not hidden)."""
    base = Path(root)
    for cfg in sorted(base.rglob("config.json")):
        rel = cfg.parent.relative_to(base)
        if any(part.startswith(".") for part in rel.parts):
            continue
        if is_complete(cfg.parent) and (kind is None or run_kind(cfg.parent) == kind):
            yield cfg.parent


def check_target(path: str | os.PathLike, *, overwrite: bool = False, resume: bool = False) -> str | None:
    """Whether :meth:`RunWriter.open` would accept the target (RunDirError naming the path and the
    flag that would help if not); returns its run status. Changes nothing."""
    p = Path(path).expanduser().absolute()
    if p.exists() and not p.is_dir():
        if resume:
            raise RunDirError(f"{p}: is a file, not a run directory; --resume takes the run directory")
        raise RunDirError(f"{p}: exists and is not a directory; choose another --out")
    parent = next((a for a in p.parents if a.exists()), None)
    if parent is not None and not parent.is_dir():
        raise RunDirError(f"{p}: {parent} is not a directory; choose another --out")
    status = run_status(p)
    if status is None and p.is_dir() and any(p.iterdir()):
        raise RunDirError(f"{p}: not empty and not a prefekf run directory; nothing there is touched — choose another --out")
    if resume and status is None:
        raise RunDirError(f"{p}: no run to resume here")
    if status == "complete" and not overwrite and not resume:
        raise RunDirError(f"{p}: holds a complete run; pass --overwrite to replace it (or choose another --out)")
    if status in ("running", "failed") and not (overwrite or resume) and has_progress(p):
        raise RunDirError(f"{p}: holds an incomplete run (status {status}); continue it with --resume {p} "
                          "or replace it with --overwrite")
    return status


class Checkpoints:
    """The method state after the last step, one ``.npy`` per state leaf: a leaf that did
    not change since the last checkpoint (by identity: the EKF's basis ``[P, d]`` never
    does) is not written again; ``meta.json``, written last, names every leaf's file and
    is the commit point, so a kill mid-way leaves the previous checkpoint intact."""

    def __init__(self, folder: Path):
        self.folder = folder
        self._leaf_ids: dict[int, tuple[int, str]] = {}

    def write(self, leaves: Sequence[Any], meta: dict[str, Any]) -> None:
        d = self.folder
        try:
            d.mkdir(exist_ok=True)
        except OSError as e:
            raise os_error(d, e) from None
        step = int(meta["step"])
        names = []
        for i, leaf in enumerate(leaves):
            known = self._leaf_ids.get(i)
            if known is not None and known[0] == id(leaf) and (d / known[1]).is_file():
                names.append(known[1])
                continue
            name = f"leaf{i}.step{step}.npy"
            replace_into(d / name, lambda t, a=np.asarray(leaf): save_npy(t, a))
            self._leaf_ids[i] = (id(leaf), name)
            names.append(name)
        write_json(d / "meta.json", {**meta, "leaves": names})
        for f in d.glob("leaf*.npy"):
            if f.name not in names:
                f.unlink(missing_ok=True)

    def read(self) -> tuple[dict[str, Any], list[np.ndarray]] | None:
        d = self.folder
        if not (d / "meta.json").is_file():
            return None
        meta = read_json(d / "meta.json")
        leaves = []
        for name in meta.get("leaves", []):
            try:
                leaves.append(np.load(d / name, allow_pickle=False))
            except (OSError, ValueError) as e:
                raise RunDirError(f"{d / name}: damaged checkpoint ({e}); rerun with --overwrite") from None
        return meta, leaves


class RunWriter:
    """Writes one run directory (see the module docstring); holds its lock while open."""

    def __init__(self, path: Path, lock_fd: int, marker: dict[str, Any]):
        self.path, self._lock_fd, self.marker = path, lock_fd, marker
        self._checkpoints = Checkpoints(path / CHECKPOINT)

    @classmethod
    def open(cls, path: str | os.PathLike, *, overwrite: bool = False, resume: bool = False, budget: int | None = None,
             kind: str = REWARD_KIND) -> "RunWriter":
        """Check the target, create it if needed, take the lock; raise RunDirError (naming
        the path and the flag that would help) before any computation. ``kind`` is
        recorded in a new marker (module docstring); resuming a run of another kind is
        refused."""
        p = Path(path).expanduser().absolute()
        status = check_target(p, overwrite=overwrite, resume=resume)
        try:
            p.mkdir(parents=True, exist_ok=True)
            fd = os.open(p / LOCK, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as e:
            raise os_error(p, e) from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(fd)
            raise RunDirError(f"{p}: another prefekf process is writing this run directory") from None
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}\n".encode())
        clean_leftovers(p)
        if status is not None and not resume and (overwrite or status != "complete"):  # check_target allowed it
            for name in _OWN:
                if name != LOCK:
                    target = p / name
                    shutil.rmtree(target) if target.is_dir() else target.unlink(missing_ok=True)
            status = None
        now = time.strftime("%Y-%m-%dT%H:%M:%S%z")
        marker = read_json(p / MARKER) if status is not None and (p / MARKER).is_file() else \
            {"format": "prefekf-run", "format_version": RUN_FORMAT_VERSION, "created": now}
        if status is not None and marker.get("format_version") != RUN_FORMAT_VERSION:
            os.close(fd)
            raise RunDirError(f"{p}: written in run directory format version {marker.get('format_version', 1)}; "
                              f"resuming needs version {RUN_FORMAT_VERSION} (rerun it with --overwrite)")
        if status is None and kind != REWARD_KIND:
            marker["kind"] = kind
        if status is not None and resume and str(marker.get("kind") or REWARD_KIND) != kind:
            os.close(fd)
            raise RunDirError(f"{p}: holds a {marker.get('kind') or REWARD_KIND} run, not a {kind} run; choose another --out")
        writer = cls(p, fd, marker)
        if status != "complete":
            writer._set_marker(status="running", budget=budget, step=marker.get("step"))
        return writer

    @staticmethod
    @contextlib.contextmanager
    def guarding(writer: "RunWriter | None") -> Iterator[None]:
        """Around a run's computation: an error marks an incomplete run failed; the lock is always released."""
        try:
            yield
        except BaseException as e:
            if writer is not None and writer.status != "complete" and not isinstance(e, RunDirError):
                writer.fail(f"{type(e).__name__}: {e}")
            raise
        finally:
            if writer is not None:
                writer.close()

    def close(self) -> None:
        if self._lock_fd >= 0:
            os.close(self._lock_fd)  # releases the lock
            self._lock_fd = -1

    def __enter__(self) -> "RunWriter":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    @property
    def status(self) -> str:
        return str(self.marker.get("status"))

    def _set_marker(self, **changes: Any) -> None:
        self.marker.update({k: v for k, v in changes.items() if v is not None}, updated=time.strftime("%Y-%m-%dT%H:%M:%S%z"))
        write_json(self.path / MARKER, self.marker)

    # -- while running
    def write_config(self, config: dict[str, Any]) -> None:
        write_json(self.path / "config.json", config)

    def write_metrics(self, rows: Sequence[dict[str, Any]], columns: Sequence[str]) -> None:
        cols = list(columns) + sorted({k for r in rows for k in r} - set(columns))
        write_json(self.path / "metrics.json", {"columns": cols, "rows": list(rows)})

    def checkpoint(self, leaves: Sequence[Any], meta: dict[str, Any]) -> None:
        """Commit the state after step ``meta["step"]`` (see :class:`Checkpoints`)."""
        self._checkpoints.write(leaves, meta)
        self._set_marker(step=int(meta["step"]))

    def fail(self, error: str) -> None:
        self._set_marker(status="failed", error=error)

    def complete(self, *, config: dict[str, Any], rows: Sequence[dict[str, Any]], columns: Sequence[str], summary: dict[str, Any],
                 posterior: dict[str, np.ndarray] | None, figure: Callable[[Path], None] | None = None,
                 arrays: dict[str, dict[str, np.ndarray]] | None = None, csv_columns: Sequence[str] | None = None) -> None:
        """Write the final files, then mark the run complete and drop the checkpoint.

        ``posterior`` goes to ``posterior.npz`` (None: no such file), each entry of
        ``arrays`` to its own ``.npz`` (e.g. ``{"policy.npz": {...}}``); ``metrics.csv``
        has ``csv_columns`` (default: every column of ``metrics.json``)."""
        self.write_config(config)
        self.write_metrics(rows, columns)
        self.write_csv(rows, csv_columns or read_json(self.path / "metrics.json")["columns"])
        write_json(self.path / "summary.json", summary)
        if posterior is not None:
            save_arrays(self.path / "posterior.npz", posterior)
        for name, arrs in (arrays or {}).items():
            save_arrays(self.path / name, arrs)
        if figure is not None:
            replace_into(self.path / "metrics.png", figure)
        self._set_marker(status="complete", step=int(rows[-1]["step"]) if rows else 0, error=None)
        self.marker.pop("error", None)
        write_json(self.path / MARKER, self.marker)
        shutil.rmtree(self.path / CHECKPOINT, ignore_errors=True)

    def write_csv(self, rows: Sequence[dict[str, Any]], cols: Sequence[str]) -> None:
        """Atomically write ``metrics.csv`` with the columns ``cols`` (missing values empty)."""

        def write_csv(t: Path) -> None:
            with open(t, "w", newline="") as f:
                w = csv.DictWriter(f, fieldnames=list(cols), extrasaction="ignore")
                w.writeheader()
                for r in rows:
                    w.writerow({k: "" if r.get(k) is None else r.get(k) for k in cols})

        replace_into(self.path / "metrics.csv", write_csv)

    def read_checkpoint(self) -> tuple[dict[str, Any], list[np.ndarray]] | None:
        """``(meta, leaves)`` of the last committed checkpoint, or None if there is none."""
        return self._checkpoints.read()
