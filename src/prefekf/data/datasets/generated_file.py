"""The cache file of a generated dataset (the built-in MuJoCo and Maze2D tasks): reuse a
verified file, or generate the arrays and write them; then load the result.

The rules (:mod:`prefekf.data.datasets.mujoco_generated`, "Cache integrity"): a cached
file is reused only when it reads, every checksum matches, its metadata names this
recipe, seed and size (``identity``) and it holds ``num_states`` rows; otherwise it is
regenerated with a logged warning naming the cause. The cache folder is checked before
a generation starts (:func:`prefekf.data.datasets.cache.check_cache_file`).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
from pathlib import Path
from typing import Any, Callable, Mapping, NamedTuple, Sequence

import numpy as np

from .base import DatasetError, TrajectoryDataset
from .cache import check_cache_file
from .d4rl_hdf5 import load_d4rl_hdf5, write_d4rl_hdf5

__all__ = ["Generation", "options_suffix", "ensure_file", "load_file"]

log = logging.getLogger(__name__)


class Generation(NamedTuple):
    """One generated file's settings: what its metadata must say and how to make it.

    identity: metadata a reusable file carries (recipe version, seed, size, settings)
    generate: () -> (arrays, metadata); arrays hold the D4RL fields plus what
        ``extra_fields`` picks out
    extra_fields: arrays -> the extra HDF5 fields, by their path in the file
    summary: metadata -> what the log line says was generated
    """

    name: str
    seed: int
    num_states: int
    identity: Mapping[str, Any]
    generate: Callable[[], tuple[dict[str, np.ndarray], dict[str, Any]]]
    extra_fields: Callable[[dict[str, np.ndarray]], dict[str, np.ndarray]]
    summary: Callable[[dict[str, Any]], str]


def options_suffix(recipe: Any, base: Any, option_names: Sequence[str]) -> str:
    """The file-name suffix of non-default generation options: ``""`` for the task's own
    recipe, else ``-`` and 8 hex digits of the changed options' hash."""
    changed = {k: getattr(recipe, k) for k in option_names if getattr(recipe, k) != getattr(base, k)}
    return "-" + hashlib.sha1(json.dumps(changed, sort_keys=True).encode()).hexdigest()[:8] if changed else ""


def _check_cached(ds: TrajectoryDataset, gen: Generation) -> None:
    md = ds.metadata
    for k, v in gen.identity.items():
        if md.get(k) != v:
            raise DatasetError(f"{ds.source}: metadata '{k}' is {md.get(k)!r}, expected {v!r}")
    if ds.num_states != gen.num_states:
        raise DatasetError(f"{ds.source}: field 'observations' has {ds.num_states} rows, expected {gen.num_states}")


def ensure_file(path: Path, gen: Generation, *, force: bool) -> tuple[Path, TrajectoryDataset | None]:
    """The cache file's path, and the verified dataset when an existing file was reused."""
    if not force and path.is_file():
        try:
            ds = load_d4rl_hdf5(path, name=gen.name, verify_checksum=True)
            _check_cached(ds, gen)
            return path, ds
        except DatasetError as exc:
            log.warning("cached dataset %s is stale or damaged (%s); regenerating", path, exc)
    check_cache_file(path)  # before the generation, not after it
    log.info("generating %s (seed=%d, num_states=%d) into %s", gen.name, gen.seed, gen.num_states, path)
    arrays, md = gen.generate()
    write_d4rl_hdf5(path, arrays["observations"], arrays["actions"], arrays["rewards"], arrays["terminals"],
                    arrays["timeouts"], qpos=arrays["qpos"], qvel=arrays["qvel"],
                    next_observations=arrays["next_observations"], metadata=md, extra_fields=gen.extra_fields(arrays))
    log.info("generated %s in %.1f s: %s", gen.name, md["generation_seconds"], gen.summary(md))
    return path, None


def load_file(name: str, ensure: Callable[[bool], tuple[Path, TrajectoryDataset | None]], *, force: bool
              ) -> TrajectoryDataset:
    """Load a generated task through ``ensure(force) -> (path, dataset or None)`` (its
    :func:`ensure_file`): ``kind="generated"``, ``source="builtin:NAME"`` and the file's
    ``cache_path`` in the metadata. A file that cannot be read back right after it was
    written (damaged in between) is generated once more."""
    path, ds = ensure(force)
    if ds is None:
        try:
            ds = load_d4rl_hdf5(path, name=name, verify_checksum=True)
        except DatasetError as exc:
            log.warning("generated dataset %s unreadable (%s); regenerating", path, exc)
            path, _ = ensure(True)
            ds = load_d4rl_hdf5(path, name=name, verify_checksum=True)
    md = dict(ds.metadata)
    md["cache_path"] = str(path)
    return dataclasses.replace(ds, kind="generated", source=f"builtin:{name}", metadata=md)
