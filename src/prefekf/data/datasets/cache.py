"""The dataset cache folder: where generated datasets live, and checks before writing there.

Generated datasets are written to ``cache_root() / "datasets"``. Before spending seconds
on a generation, :func:`check_cache_file` makes sure the result can be stored: the
folder exists (or can be made) and accepts a new file, and the file's own path is not
taken by something else (a folder). Nothing in the cache that prefekf did not write is
ever removed; such an obstacle is reported instead.
"""

from __future__ import annotations

import os
import re
import tempfile
from pathlib import Path

from .base import DatasetError

__all__ = ["cache_root", "check_cache_file", "os_reason"]

_HINT = "set PREFEKF_CACHE_DIR to a writable folder"


def cache_root(cache_dir: str | os.PathLike[str] | None = None) -> Path:
    """The prefekf cache folder: ``cache_dir`` if given, else ``$PREFEKF_CACHE_DIR``,
    else ``$XDG_CACHE_HOME/prefekf``, else ``~/.cache/prefekf``."""
    if cache_dir is not None:
        return Path(cache_dir).expanduser()
    env = os.environ.get("PREFEKF_CACHE_DIR")
    if env:
        return Path(env).expanduser()
    xdg = os.environ.get("XDG_CACHE_HOME")
    if xdg:
        return Path(xdg).expanduser() / "prefekf"
    return Path.home() / ".cache" / "prefekf"


def os_reason(exc: BaseException) -> str:
    """A one-line reason for an OS / HDF5 error: ``strerror`` when there is one, else the
    C library's message inside an HDF5 error (``... error message = 'File too large'``),
    else the error text on one line."""
    text = " ".join(str(getattr(exc, "strerror", None) or exc).split())
    m = re.search(r"error message = '([^']+)'", text)
    return m.group(1) if m else (text or type(exc).__name__)


def check_cache_file(path: str | os.PathLike[str]) -> None:
    """Make sure a cache file can be (re)written at ``path``, before computing its content.

    Creates the parent folder if needed and probes it with a temporary file (removed
    again), so permission problems, read-only file systems and a full disk that refuses
    new files show up here rather than after the generation.

    Raises:
        DatasetError: ``path`` is a folder (or another non-file), or its folder cannot be
            created or written; one line naming the path.
    """
    p = Path(path)
    if p.exists() and not p.is_file():
        kind = "a folder" if p.is_dir() else "not a regular file"
        raise DatasetError(
            f"{p}: cache file path is {kind}; prefekf will not remove it: remove it yourself or {_HINT}"
        )
    folder = p.parent
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise DatasetError(f"{folder}: cache folder cannot be created ({os_reason(exc)}); {_HINT}") from exc
    try:
        fd, probe = tempfile.mkstemp(prefix=".prefekf-probe-", dir=folder)
    except OSError as exc:
        raise DatasetError(f"{folder}: cache folder is not writable ({os_reason(exc)}); {_HINT}") from exc
    os.close(fd)
    try:
        os.unlink(probe)
    except OSError:
        pass
