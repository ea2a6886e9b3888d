"""D4RL-schema HDF5 files whose ``observations`` are images.

The schema of :mod:`prefekf.data.datasets.d4rl_hdf5` (one row per step, D4RL's
alignment: row ``t`` holds ``s_t``, ``a_t`` and the reward ``r_t`` of that step; episodes
end after ``terminals`` / ``timeouts``), with ``observations`` uint8 ``[T, H, W, 3]`` or
``[T, 3, H, W]``. Frames stay on disk and are read in chunks; the file's other fields
are read whole. A file that also stores ``infos/qpos`` / ``infos/qvel`` keeps them in its
metadata's ``optional_fields``, but the observations are frames, so there are no state
vectors (``observations`` of the dataset are ``[T, 0]``) and no EPIC distance.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .base import DatasetError
from .d4rl_hdf5 import split_episodes
from .images import ImageDataset, Shard, ShardedFrames, frames_layout

__all__ = ["has_image_observations", "load_image_hdf5"]


def has_image_observations(path: Path) -> bool:
    """Whether a HDF5 file's ``observations`` are 4-D (frames)."""
    import h5py

    try:
        with h5py.File(path, "r") as f:
            obs = f.get("observations")
            return isinstance(obs, h5py.Dataset) and obs.ndim == 4
    except OSError:
        return False


def _flags(f, where: str, name: str, T: int, required: bool) -> np.ndarray:
    if name not in f:
        if required:
            raise DatasetError(f"{where}: missing required field '{name}'")
        return np.zeros(T, bool)
    a = np.asarray(f[name][()])
    if a.ndim == 2 and a.shape[1] == 1:
        a = a[:, 0]
    if a.shape != (T,):
        raise DatasetError(f"{where}: field '{name}' has shape {a.shape}, expected ({T},) like 'observations'")
    return a != 0


def load_image_hdf5(path: str | Path, *, name: str | None = None, require_rewards: bool = True) -> ImageDataset:
    """A D4RL-schema file with image observations (module docstring)."""
    import h5py

    p = Path(path)
    where = str(p)
    try:
        f = h5py.File(p, "r")
    except OSError as exc:
        raise DatasetError(f"{where}: not a readable HDF5 file ({exc})") from exc
    with f:
        obs = f["observations"]
        channels_first = frames_layout(obs.shape, obs.dtype, where, "observations")
        T = int(obs.shape[0])
        hw = tuple(obs.shape[2:]) if channels_first else tuple(obs.shape[1:3])
        for k in ("actions",):
            if k not in f:
                raise DatasetError(f"{where}: missing required field '{k}'")
            if f[k].shape[0] != T:
                raise DatasetError(f"{where}: field '{k}' has {f[k].shape[0]} rows, expected {T} (same as 'observations')")
        rewards = None
        if "rewards" in f:
            rewards = np.asarray(f["rewards"][()], np.float64).reshape(-1)
            if rewards.shape != (T,) or not np.all(np.isfinite(rewards)):
                raise DatasetError(f"{where}: field 'rewards' must be {T} finite numbers (one per observation)")
        elif require_rewards:
            raise DatasetError(f"{where}: missing required field 'rewards' (a dataset without rewards needs require_rewards=False)")
        terminals = _flags(f, where, "terminals", T, True)
        timeouts = _flags(f, where, "timeouts", T, False)
        optional = [k for k in ("infos/qpos", "infos/qvel") if k in f]
    starts, lengths = split_episodes(terminals | timeouts)
    frames = ShardedFrames([Shard(p, "observations", "hdf5", channels_first, np.arange(T, dtype=np.int64))], hw)
    md = {"format": "image_hdf5", "path": where, "num_terminals": int(terminals.sum()), "num_timeouts": int(timeouts.sum()),
          "stored_optional_fields": optional}
    return ImageDataset(name=name or p.stem, observations=np.zeros((T, 0), np.float32),
                        rewards=None if rewards is None else rewards.astype(np.float32), starts=starts, lengths=lengths,
                        kind="image_hdf5", source=where, metadata=md, frames=frames)
