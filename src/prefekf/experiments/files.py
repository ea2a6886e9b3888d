"""Atomic file writes and checked reads for run directories: every file is written to a
temporary name beside its target and moved into place (a kill leaves the previous
version), and every read or write failure becomes one :class:`RunDirError` naming the file.
The run-directory layout itself is :mod:`prefekf.experiments.rundir`."""

from __future__ import annotations

import errno
import json
import math
import os
from pathlib import Path
from typing import Any, Callable

import numpy as np

__all__ = ["RunDirError", "TMP_MARK", "json_safe", "os_error", "replace_into", "write_json", "read_json", "save_arrays",
           "load_arrays", "save_npy"]

#: Part of every temporary file's name (leftovers of a killed write are found by it).
TMP_MARK = ".tmp-"


class RunDirError(ValueError):
    """A run directory cannot be used as asked; the message names the path and the way out."""


def json_safe(x: Any) -> Any:
    """JSON-ready copy: NaN/inf → None, NumPy scalars/arrays → Python, tuples → lists."""
    if isinstance(x, dict):
        return {str(k): json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [json_safe(v) for v in x]
    if isinstance(x, (np.floating, float)):
        return None if not math.isfinite(float(x)) else float(x)
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, np.bool_):
        return bool(x)
    if isinstance(x, np.ndarray):
        return json_safe(x.tolist())
    return x


def os_error(path: Path, e: OSError) -> RunDirError:
    """One line naming ``path`` and what the OS said, in words."""
    what = {errno.ENOSPC: "no space left on the device", errno.EACCES: "permission denied", errno.EROFS: "read-only file system",
            errno.ENOTDIR: "a parent is not a directory", errno.EEXIST: "it exists"}.get(e.errno, e.strerror or str(e))
    return RunDirError(f"{path}: cannot write ({what})")


def replace_into(path: Path, write: Callable[[Path], None]) -> None:
    """Write ``path`` atomically: ``write(tmp)`` then ``os.replace``; OSError → RunDirError."""
    tmp = path.with_name(f".{path.name}{TMP_MARK}{os.getpid()}")
    try:
        write(tmp)
        os.replace(tmp, path)
    except OSError as e:
        tmp.unlink(missing_ok=True)
        raise os_error(path, e) from None


def write_json(path: str | os.PathLike, obj: Any) -> None:
    """Atomically write ``obj`` as JSON (NaN → null)."""
    text = json.dumps(json_safe(obj), indent=2, allow_nan=False) + "\n"
    replace_into(Path(path), lambda t: t.write_text(text))


def read_json(path: str | os.PathLike, *, expect: type | None = dict) -> Any:
    """Read a JSON file; RunDirError naming the file if missing, unreadable or not ``expect``."""
    p = Path(path)
    try:
        obj = json.loads(p.read_text())
    except FileNotFoundError:
        raise RunDirError(f"{p}: missing") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise RunDirError(f"{p}: unreadable ({e})") from None
    if expect is not None and not isinstance(obj, expect):
        raise RunDirError(f"{p}: expected a JSON {expect.__name__}, got {type(obj).__name__}")
    return obj


def save_arrays(path: str | os.PathLike, arrays: dict[str, np.ndarray]) -> None:
    """Atomically write an ``.npz`` of named arrays."""
    def write(t: Path) -> None:
        with open(t, "wb") as f:
            np.savez(f, **arrays)

    replace_into(Path(path), write)


def load_arrays(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Every array of an ``.npz``; RunDirError naming the file if it is missing or damaged."""
    p = Path(path)
    try:
        with np.load(p, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except FileNotFoundError:
        raise RunDirError(f"{p}: missing") from None
    except Exception as e:  # zipfile.BadZipFile, ValueError, OSError on a truncated file
        raise RunDirError(f"{p}: damaged or truncated ({type(e).__name__}: {e})") from None


def save_npy(path: Path, a: np.ndarray) -> None:
    """One array as ``.npy`` (for :func:`replace_into`)."""
    with open(path, "wb") as f:
        np.save(f, a)
