"""Trajectory datasets: D4RL HDF5, Minari, SOAR, generated MuJoCo and synthetic tasks.

Every reader returns a :class:`TrajectoryDataset`; :func:`load_dataset` picks the reader
from a built-in name or from the path's contents. Importing this package needs only
NumPy: h5py, gymnasium/MuJoCo and the optional minari are imported when a reader or the
generator runs.

MuJoCo chooses its OpenGL backend once, when it is first imported, and any generator here
may import it first (a pixel task generates its state task before it renders). prefekf
renders only offscreen, so an unset ``MUJOCO_GL`` becomes ``egl`` here, before any of them
runs; without it a cold pixel run on a machine with no display failed in the renderer.
"""

import os

os.environ.setdefault("MUJOCO_GL", "egl")

from .base import DatasetError, TrajectoryDataset
from .cache import cache_root
from .d4rl_hdf5 import load_d4rl_hdf5, write_d4rl_hdf5
from .minari_dataset import is_minari_dir, load_minari
from .mujoco_generated import load_generated
from .registry import BUILTIN_TASKS, DEFAULT_TASK, IMAGE_KINDS, builtin_cached, detect_kind, generate_builtin, is_image_source, list_builtin, load_dataset
from .soar import is_soar_dir, load_soar
from .synthetic import make_synthetic, synthetic_reward

__all__ = [
    "BUILTIN_TASKS",
    "builtin_cached",
    "IMAGE_KINDS",
    "is_image_source",
    "DEFAULT_TASK",
    "DatasetError",
    "TrajectoryDataset",
    "cache_root",
    "detect_kind",
    "generate_builtin",
    "is_minari_dir",
    "is_soar_dir",
    "list_builtin",
    "load_d4rl_hdf5",
    "load_dataset",
    "load_generated",
    "load_minari",
    "load_soar",
    "make_synthetic",
    "synthetic_reward",
    "write_d4rl_hdf5",
]
