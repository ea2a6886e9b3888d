"""Whether a locally generated built-in task is the *reference build*: the arrays the
results in BENCHMARKS.md and docs/results were computed on.

The generator's own arithmetic is independent of the CPU (:class:`~prefekf.data.datasets.
mujoco_recipe.GaitController`), but the simulator is compiled code: another MuJoCo
build, C library or CPU family may round differently, and a simulation amplifies one
differing bit into other trajectories. So the package records the SHA-256 of every array
of the reference build (``reference_builds.json``: task → dataset seed → field → hash, the
same hashes a generated file carries in its ``prefekf_checksums`` attribute), and
``prefekf datasets`` says whether the cached file is that build or names the fields that
differ. Only the default size (:data:`~prefekf.data.datasets.mujoco_generated.DEFAULT_NUM_STATES`
states) and default options have a reference. The Maze2D tasks are recorded the same way
(their build's versions under ``built_with_maze2d``); their generator's arithmetic is
CPU-independent too (:mod:`prefekf.data.datasets.maze_recipe`), their simulation MuJoCo's.
"""

from __future__ import annotations

import json
from functools import lru_cache
from importlib import resources
from pathlib import Path
from typing import Any

from .base import DatasetError

__all__ = ["reference_checksums", "compare_with_reference", "ReferenceCheck"]

_FILE = "reference_builds.json"


@lru_cache(maxsize=1)
def _recorded() -> dict[str, Any]:
    text = (resources.files("prefekf.data.datasets") / _FILE).read_text()
    return json.loads(text)


def reference_checksums(name: str, seed: int) -> dict[str, str] | None:
    """The reference build's ``{field: sha256}`` of task ``name`` with dataset seed
    ``seed``, or None when none is recorded."""
    return _recorded().get("tasks", {}).get(name, {}).get(str(int(seed)))


class ReferenceCheck(dict):
    """``{"reference": bool | None, "differs": [fields], "note": str}`` (a dict: JSON-ready)."""


def compare_with_reference(path: str | Path, name: str, seed: int) -> ReferenceCheck:
    """Compare the checksum record of the generated file ``path`` with the reference
    build. ``reference`` is None when no reference is recorded for (``name``, ``seed``)
    or the file has no checksum record; the file's arrays are not re-hashed (loading the
    file verifies them against its record)."""
    expected = reference_checksums(name, seed)
    if expected is None:
        return ReferenceCheck(reference=None, differs=[], note=f"no reference build recorded for {name} seed {seed}")
    import h5py

    from .d4rl_hdf5 import CHECKSUM_ATTR

    try:
        with h5py.File(path, "r") as f:
            raw = f.attrs.get(CHECKSUM_ATTR)
            have = json.loads(raw if isinstance(raw, str) else bytes(raw).decode())["datasets"] if raw is not None else None
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise DatasetError(f"{path}: cannot read its checksum record ({e})") from None
    if have is None:
        return ReferenceCheck(reference=None, differs=[], note=f"{path}: no checksum record")
    differs = sorted(k for k in set(expected) | set(have) if expected.get(k) != have.get(k))
    note = "the reference build" if not differs else f"differs from the reference build in {', '.join(differs)}"
    return ReferenceCheck(reference=not differs, differs=differs, note=note)
