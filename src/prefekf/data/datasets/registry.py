"""Dataset registry: built-in names and automatic detection of on-disk formats.

``load_dataset(x)`` accepts

* a built-in name (:data:`BUILTIN_TASKS`; ``"default"`` means :data:`DEFAULT_TASK`),
* a ``.hdf5`` / ``.h5`` file in the D4RL schema,
* a local Minari dataset folder (``data/metadata.json`` + ``data/main_data.hdf5``),
* a SOAR task folder (with ``success/`` and ``failure/``),

and detects which one it is from the name or the path's contents. With
``require_rewards=False`` D4RL files and Minari folders without rewards are accepted
(``rewards`` is then None); the default refuses them, naming the field.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path
from typing import Any, Callable, NamedTuple

import numpy as np

from .base import DatasetError, TrajectoryDataset
from .cache import cache_root, check_cache_file
from .d4rl_hdf5 import load_d4rl_hdf5, write_d4rl_hdf5
from .minari_dataset import is_minari_dir, load_minari
from .reference_builds import compare_with_reference
from .maze_generated import MAZE_TASKS, generate_maze, load_maze
from .maze_generated import cached_path as maze_cached_path
from .mujoco_generated import DEFAULT_NUM_STATES, GENERATED_TASKS, cached_path, generate_mujoco, load_generated
from .soar import is_soar_dir, load_soar
from .image_hdf5 import has_image_observations, load_image_hdf5
from .mujoco_pixels import PIXEL_TASKS, generate_pixel_task, load_pixel_task, pixel_cached_path
from .vd4rl import is_npz_episode_dir, is_vd4rl_hdf5_dir, load_npz_episodes, load_vd4rl_hdf5
from .synthetic import _synthetic_arrays, make_synthetic

__all__ = ["BUILTIN_TASKS", "DEFAULT_TASK", "IMAGE_KINDS", "builtin_cached", "list_builtin", "load_dataset", "generate_builtin",
           "detect_kind", "is_image_source"]

log = logging.getLogger(__name__)

BUILTIN_TASKS: dict[str, str] = {
    **{name: recipe.description for name, recipe in GENERATED_TASKS.items()},
    **{name: recipe.description for name, recipe in MAZE_TASKS.items()},
    "synthetic": "tiny synthetic random-walk task with known reward tanh(s @ w) + 0.5 s[0] (60 x 100 steps, 4-D)",
    **{name: recipe.description for name, recipe in PIXEL_TASKS.items()},
}
DEFAULT_TASK = "halfcheetah-mixed"
_ALIASES = {"default": DEFAULT_TASK}
_HDF5_SUFFIXES = (".hdf5", ".h5")


class _Generated(NamedTuple):
    """How a generated built-in task is cached, generated and loaded."""

    cached_path: Callable[..., Path]
    generate: Callable[..., Path]
    load: Callable[..., TrajectoryDataset]
    env_id: str


#: Every generated built-in task: the MuJoCo locomotion tasks and the Maze2D tasks.
_GENERATED = {**{n: _Generated(cached_path, generate_mujoco, load_generated, r.env_id) for n, r in GENERATED_TASKS.items()},
              **{n: _Generated(maze_cached_path, generate_maze, load_maze, r.env_id) for n, r in MAZE_TASKS.items()}}


def _canonical(name: str) -> str | None:
    key = name.strip().lower()
    key = _ALIASES.get(key, key)
    return key if key in BUILTIN_TASKS else None


def builtin_cached(name: str, *, seed: int = 0, cache_dir: str | os.PathLike[str] | None = None) -> bool | None:
    """Whether a generated built-in task's file is in the cache (True/False; not verified
    here, loading verifies it); None for anything that is not generated (the synthetic
    task, files, folders)."""
    canon = _canonical(name) if isinstance(name, str) else None
    if canon in PIXEL_TASKS:
        return pixel_cached_path(canon, seed=seed, cache_dir=cache_dir).is_file()
    if canon not in _GENERATED:
        return None
    return _GENERATED[canon].cached_path(canon, seed=seed, cache_dir=cache_dir).is_file()


def list_builtin(*, seed: int = 0, cache_dir: str | os.PathLike[str] | None = None) -> list[dict[str, Any]]:
    """One dict per built-in task: ``name``, ``description``, ``kind``, ``default``,
    ``cached`` (:func:`builtin_cached`: None for the synthetic task, made in memory), and
    for generated tasks ``env_id``, ``num_states`` and, once cached, ``reference``
    (:func:`~prefekf.data.datasets.reference_builds.compare_with_reference`: whether the local
    file is the build the published results used)."""
    out = []
    for name, desc in BUILTIN_TASKS.items():
        row: dict[str, Any] = {"name": name, "description": desc, "default": name == DEFAULT_TASK,
                               "cached": builtin_cached(name, seed=seed, cache_dir=cache_dir)}
        if name in _GENERATED:
            gen = _GENERATED[name]
            row.update(kind="generated", env_id=gen.env_id, num_states=DEFAULT_NUM_STATES)
            if row["cached"]:
                row["reference"] = compare_with_reference(gen.cached_path(name, seed=seed, cache_dir=cache_dir), name, seed)
        elif name in PIXEL_TASKS:
            row.update(kind="generated-pixels", env_id=PIXEL_TASKS[name].env_id, num_states=PIXEL_TASKS[name].num_frames)
        else:
            row.update(kind="synthetic")
        out.append(row)
    return out


def detect_kind(name_or_path: str | os.PathLike[str]) -> str:
    """``"builtin" | "d4rl" | "image_hdf5" | "minari" | "soar" | "vd4rl_hdf5" | "vd4rl_npz"`` for a name
    or path, or raise DatasetError."""
    if isinstance(name_or_path, str) and _canonical(name_or_path) is not None:
        return "builtin"
    p = Path(name_or_path).expanduser()
    if not p.exists():
        raise DatasetError(
            f"{name_or_path}: not a built-in dataset name ({', '.join(['default', *BUILTIN_TASKS])}) "
            "and no such file or directory"
        )
    if p.is_file():
        import h5py

        if p.suffix.lower() in _HDF5_SUFFIXES or h5py.is_hdf5(p):
            return "image_hdf5" if h5py.is_hdf5(p) and has_image_observations(p) else "d4rl"
        raise DatasetError(f"{p}: unrecognised dataset file (expected a D4RL .hdf5/.h5 file)")
    if is_minari_dir(p):
        return "minari"
    if is_soar_dir(p):
        return "soar"
    if is_vd4rl_hdf5_dir(p):
        return "vd4rl_hdf5"
    if is_npz_episode_dir(p):
        return "vd4rl_npz"
    raise DatasetError(
        f"{p}: unrecognised dataset folder (expected a Minari dataset folder with data/metadata.json, "
        f"a SOAR task folder with success/ and failure/, a V-D4RL folder of numbered .hdf5 shards or a folder of .npz "
        f"episodes); built-in names: {', '.join(BUILTIN_TASKS)}"
    )


#: Kinds of :func:`detect_kind` whose steps are camera frames (besides the built-in pixel tasks).
IMAGE_KINDS = ("image_hdf5", "vd4rl_hdf5", "vd4rl_npz")


def is_image_source(name_or_path: str | os.PathLike[str]) -> bool:
    """Whether a dataset name or path is image data, without loading it: a built-in pixel
    task's name (not rendered here) or a path :func:`detect_kind` finds to be image data.
    False for anything :func:`detect_kind` refuses (loading reports that)."""
    try:
        kind = detect_kind(name_or_path)
    except DatasetError:
        return False
    if kind == "builtin":
        return _canonical(str(name_or_path)) in PIXEL_TASKS
    return kind in IMAGE_KINDS


def load_dataset(
    name_or_path: str | os.PathLike[str],
    *,
    seed: int = 0,
    cache_dir: str | os.PathLike[str] | None = None,
    num_states: int | None = None,
    require_rewards: bool = True,
) -> TrajectoryDataset:
    """Load a dataset by built-in name or path, detecting its kind.

    Args:
        name_or_path: a built-in name (``"default"``, ``"halfcheetah-mixed"``,
            ``"hopper-mixed"``, ``"walker2d-mixed"``, ``"synthetic"``), a D4RL HDF5
            file, a Minari dataset folder or a SOAR task folder.
        seed: seed of built-in datasets (ignored for files).
        cache_dir: cache root for generated datasets (default: see ``cache_root``).
        num_states: size of generated datasets (default 50,000; ignored otherwise).
        require_rewards: when False, a D4RL file or Minari folder without rewards is
            accepted and ``rewards`` is None (built-in and SOAR datasets always have
            rewards; SOAR's are zeros).

    Raises:
        DatasetError: unknown name / missing path (listing the built-in names) or any
            reader error.
    """
    kind = detect_kind(name_or_path)
    if kind == "builtin":
        name = _canonical(str(name_or_path))
        assert name is not None
        if name == "synthetic":
            return make_synthetic(seed=seed)
        if name in PIXEL_TASKS:
            return load_pixel_task(name, seed=seed, cache_dir=cache_dir)
        return _GENERATED[name].load(name, seed=seed, num_states=num_states or DEFAULT_NUM_STATES, cache_dir=cache_dir)
    p = Path(name_or_path).expanduser()
    if kind == "d4rl":
        return load_d4rl_hdf5(p, require_rewards=require_rewards)
    if kind == "minari":
        return load_minari(p, require_rewards=require_rewards)
    if kind == "image_hdf5":
        return load_image_hdf5(p, require_rewards=require_rewards)
    if kind == "vd4rl_hdf5":
        return load_vd4rl_hdf5(p)
    if kind == "vd4rl_npz":
        return load_npz_episodes(p)
    return load_soar(p)


def generate_builtin(
    name: str,
    *,
    seed: int = 0,
    cache_dir: str | os.PathLike[str] | None = None,
    force: bool = False,
    num_states: int | None = None,
) -> Path:
    """Make sure a built-in dataset exists as a D4RL HDF5 file in the cache; return its path.

    Generated MuJoCo tasks are generated once and reused (``force`` regenerates). The
    ``synthetic`` task is exported (states, state increments as actions, rewards, a
    timeout at the end of each trajectory) to ``<cache>/datasets/synthetic-seed{seed}.hdf5``;
    an existing export is reused when its checksums match (else rewritten).

    Raises:
        DatasetError: unknown name, or the cache cannot hold the file (one line naming
            the path).
    """
    canon = _canonical(name)
    if canon is None:
        raise DatasetError(f"{name}: not a built-in dataset name ({', '.join(['default', *BUILTIN_TASKS])})")
    if canon in PIXEL_TASKS:
        return generate_pixel_task(canon, seed=seed, cache_dir=cache_dir, force=force)
    if canon != "synthetic":
        return _GENERATED[canon].generate(canon, seed=seed, num_states=num_states or DEFAULT_NUM_STATES, cache_dir=cache_dir,
                                          force=force)
    path = cache_root(cache_dir) / "datasets" / f"synthetic-seed{int(seed)}.hdf5"
    if path.is_file() and not force:
        try:
            load_d4rl_hdf5(path, verify_checksum=True)
            return path
        except DatasetError as exc:
            log.warning("cached dataset %s is stale or damaged (%s); rewriting it", path, exc)
    check_cache_file(path)
    ds = make_synthetic(seed=seed)
    n, L, D = ds.num_trajectories, int(ds.lengths[0]), ds.obs_dim
    _, actions = _synthetic_arrays(seed, n, L, D)
    timeouts = np.zeros(ds.num_states, dtype=bool)
    timeouts[ds.starts + ds.lengths - 1] = True
    return write_d4rl_hdf5(
        path,
        ds.observations,
        actions.reshape(-1, D),
        ds.rewards,
        np.zeros(ds.num_states, dtype=bool),
        timeouts,
        metadata={**ds.metadata, "name": "synthetic", "kind": "synthetic"},
    )

