"""Image trajectories: :class:`ImageDataset`, a :class:`TrajectoryDataset` whose steps
have camera frames, and the frame sources the readers hand it.

Frames are ``uint8 [T, H, W, 3]`` (RGB, channels last), one per stored step, in the
dataset's row order. A source reads them on demand (:meth:`FrameSource.read`), so a
folder of several GB is never loaded whole: :class:`ArrayFrames` holds them in memory
(the built-in pixel tasks, 10,000 frames), :class:`ShardedFrames` reads rows from HDF5
shards or ``.npz`` episode files in chunks, keeping a few recently read files open.

``observations`` are the steps' state vectors when the data have them (the built-in
pixel tasks: the state twin of the frames) and an empty ``[T, 0]`` array otherwise (a
V-D4RL folder): the image reward model reads the frames, never these.

:func:`frame_stack_rows` gives, for each row, the rows of its frame stack: the frame and
the ``k − 1`` before it in the same trajectory, the first frame repeated at the start
(as DrQ and V-D4RL stack frames).
"""

from __future__ import annotations

import hashlib
import zipfile
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace
from typing import Any, NamedTuple, Protocol

import numpy as np

from .base import DatasetError, TrajectoryDataset

__all__ = ["FrameSource", "ArrayFrames", "Shard", "ShardedFrames", "ImageDataset", "is_image_dataset", "frame_stack_rows",
           "trajectory_of_rows", "npz_header", "frames_layout"]


class FrameSource(Protocol):
    """Frames of a dataset: ``shape`` is ``(T, H, W, 3)``; ``read(rows)`` gives
    ``uint8 [len(rows), H, W, 3]`` for any int array of rows."""

    shape: tuple[int, int, int, int]

    def read(self, rows: np.ndarray) -> np.ndarray: ...


class ArrayFrames:
    """Frames held in memory."""

    def __init__(self, frames: np.ndarray):
        self.frames = frames
        self.shape = tuple(int(s) for s in frames.shape)

    def read(self, rows: np.ndarray) -> np.ndarray:
        return self.frames[np.asarray(rows, np.int64)]


class Shard(NamedTuple):
    """One file of frames: ``path``, the array's name in it, ``kind`` (``hdf5`` | ``npz``),
    ``channels_first`` (stored ``[n, 3, H, W]``), and ``rows`` (int64 ``[m]``: the rows of
    the file that are dataset rows, in order)."""

    path: Path
    key: str
    kind: str
    channels_first: bool
    rows: np.ndarray


class ShardedFrames:
    """Frames spread over files (:class:`Shard`), read in chunks: the rows asked for are
    grouped by file and each file reads the span between its first and last row in one
    slice (HDF5) or loads its array once (``.npz``; the ``cache`` most recent are kept)."""

    def __init__(self, shards: list[Shard], hw: tuple[int, int], cache: int = 4):
        self.shards, self.cache = shards, cache
        self.shape = (int(sum(s.rows.size for s in shards)), int(hw[0]), int(hw[1]), 3)
        self._offsets = np.cumsum([0] + [s.rows.size for s in shards])
        self._loaded: OrderedDict[int, Any] = OrderedDict()

    def _file(self, i: int) -> Any:
        if i in self._loaded:
            self._loaded.move_to_end(i)
            return self._loaded[i]
        s = self.shards[i]
        if s.kind == "hdf5":
            import h5py

            handle: Any = h5py.File(s.path, "r")[s.key]
        else:
            with np.load(s.path) as f:
                handle = f[s.key]
        self._loaded[i] = handle
        while len(self._loaded) > self.cache:
            old = self._loaded.popitem(last=False)[1]
            if hasattr(old, "file"):
                old.file.close()
        return handle

    def read(self, rows: np.ndarray) -> np.ndarray:
        rows = np.asarray(rows, np.int64)
        out = np.empty((rows.size, *self.shape[1:]), np.uint8)
        shard = np.searchsorted(self._offsets, rows, side="right") - 1
        for i in np.unique(shard):
            pick = np.flatnonzero(shard == i)
            local = self.shards[i].rows[rows[pick] - self._offsets[i]]
            out[pick] = self._read_local(int(i), local)
        return out

    def _read_local(self, i: int, local: np.ndarray) -> np.ndarray:
        """Rows of file ``i``: each run of wanted rows with gaps under 64 rows is one slice."""
        handle, uniq = self._file(i), np.unique(local)
        cuts = np.flatnonzero(np.diff(uniq) > 64) + 1
        blocks = []
        for run in np.split(uniq, cuts):
            lo, hi = int(run[0]), int(run[-1]) + 1
            blocks.append(np.asarray(handle[lo:hi])[run - lo])
        block = np.concatenate(blocks)[np.searchsorted(uniq, local)]
        return np.moveaxis(block, 1, -1) if self.shards[i].channels_first else block


def frames_layout(shape: tuple[int, ...], dtype: Any, where: str, field_name: str) -> bool:
    """Whether stored frames are channels-first; DatasetError unless ``uint8`` ``[n, H, W,
    3]`` or ``[n, 3, H, W]``."""
    if np.dtype(dtype) != np.uint8:
        raise DatasetError(f"{where}: field '{field_name}' has dtype {np.dtype(dtype)}; image pixels must be uint8")
    if len(shape) != 4:
        raise DatasetError(f"{where}: field '{field_name}' has shape {tuple(shape)}; images must be [n, H, W, 3] or [n, 3, H, W]")
    if shape[-1] == 3:
        return False
    if shape[1] == 3:
        return True
    raise DatasetError(f"{where}: field '{field_name}' has shape {tuple(shape)}; expected 3 colour channels "
                       "([n, H, W, 3] or [n, 3, H, W])")


def npz_header(path: Path, key: str) -> tuple[tuple[int, ...], np.dtype]:
    """Shape and dtype of array ``key`` in an ``.npz`` file, read from its header only."""
    with zipfile.ZipFile(path) as z:
        name = f"{key}.npy"
        if name not in z.namelist():
            raise DatasetError(f"{path}: missing field '{key}'")
        with z.open(name) as f:
            version = np.lib.format.read_magic(f)
            read = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
            shape, _, dtype = read(f)
    return tuple(int(s) for s in shape), np.dtype(dtype)


@dataclass(frozen=True, eq=False)
class ImageDataset(TrajectoryDataset):
    """A :class:`TrajectoryDataset` with a frame per step (module docstring).

    Attributes (beyond the base class): ``frames`` a :class:`FrameSource` with one frame
    per row; ``observations`` the state vectors or ``[T, 0]``."""

    frames: Any = field(default=None)

    def __post_init__(self) -> None:
        where = self.source or self.name
        if self.observations.ndim == 2 and self.observations.shape[1] == 0:
            # the base checks of everything but the (absent) state features
            T = self.observations.shape[0]
            TrajectoryDataset.__post_init__(SimpleNamespace(**{**vars(self), "observations": np.broadcast_to(np.zeros((1, 1), np.float32), (T, 1))}))
        else:
            super().__post_init__()
        if self.frames is None:
            raise DatasetError(f"{where}: an image dataset needs frames")
        if int(self.frames.shape[0]) != self.observations.shape[0]:
            raise DatasetError(f"{where}: {self.frames.shape[0]} frames for {self.observations.shape[0]} steps")

    @property
    def has_state(self) -> bool:
        """Whether ``observations`` hold state vectors (the built-in pixel tasks)."""
        return self.observations.shape[1] > 0

    @property
    def frame_shape(self) -> tuple[int, int, int]:
        return tuple(int(s) for s in self.frames.shape[1:])

    @property
    def frames_digest(self) -> str:
        """SHA-256 over the frames' shape and every ``⌈T/64⌉``-th frame (the dataset
        fingerprint's share of the frames: hashing every frame of a several-GB folder would
        cost a full read; rewards and trajectory bounds are hashed whole)."""
        T = int(self.frames.shape[0])
        rows = np.arange(0, T, max(1, -(-T // 64)))
        h = hashlib.sha256(f"{self.frames.shape}".encode())
        h.update(np.ascontiguousarray(self.frames.read(rows)).tobytes())
        return h.hexdigest()

    def summary(self) -> dict[str, Any]:
        return {**super().summary(), "frame_shape": list(self.frame_shape), "has_state": self.has_state}


def is_image_dataset(ds: Any) -> bool:
    return isinstance(ds, ImageDataset)


def trajectory_of_rows(ds: TrajectoryDataset, rows: np.ndarray) -> np.ndarray:
    """The trajectory index of each row."""
    return np.searchsorted(ds.starts, np.asarray(rows, np.int64), side="right") - 1


def frame_stack_rows(ds: TrajectoryDataset, rows: np.ndarray, k: int) -> np.ndarray:
    """int64 ``[n, k]``: for each row, the rows of its ``k`` frames, oldest first, never
    before its trajectory's first row (module docstring)."""
    rows = np.asarray(rows, np.int64)
    first = ds.starts[trajectory_of_rows(ds, rows)]
    back = np.arange(k - 1, -1, -1, dtype=np.int64)
    return np.maximum(rows[:, None] - back[None, :], first[:, None])
