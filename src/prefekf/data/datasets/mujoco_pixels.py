"""Built-in pixel tasks: camera frames rendered from the stored simulator states of a
built-in MuJoCo task (paper appendix "Reward learning from pixel data", where V-D4RL
renders 84×84 frames of D4RL's trajectories).

Recipe (version :data:`PIXEL_RECIPE_VERSION`), for ``NAME-pixels`` built from the state
task ``NAME`` (:data:`PIXEL_TASKS`):

1. **Subset.** Windows of ``window`` (200) consecutive steps, one per trajectory of the
   state task, from trajectories taken in the order of a fixed permutation
   (``np.random.default_rng([seed, 0x91C5])``), each window at a random offset inside its
   trajectory (the whole trajectory when it is shorter), until ``num_frames`` (10,000)
   steps are stored; the last window is cut to fit. A window is a trajectory of the pixel
   task: it ends in a terminal where the state trajectory's terminal step is inside it,
   else in a timeout. Every stored step keeps the state task's observation, action,
   reward, next observation and simulator state, so the true reward, the oracle's labels
   and EPIC are those of the state task on the same steps (``infos/source_rows`` gives
   each step's row in the state task's file).
2. **Frames.** ``mujoco.Renderer`` at ``size`` × ``size`` (84) pixels, shadows and
   reflections off, from ``qpos``/``qvel`` set on the model with ``mj_forward``: a tracking
   camera (``mjCAMERA_TRACKING``) that follows body ``track_body`` (the torso) from the
   side, at ``distance``, ``elevation`` and ``azimuth`` (:class:`PixelRecipe`), so that the
   forward motion the reward pays for shows as the floor moving under the body.
3. **File.** The state task's fields in the D4RL schema (``observations`` are the state
   vectors: the *state twin* of the frames) plus ``infos/pixels`` uint8 ``[T, size, size,
   3]``, with a SHA-256 checksum of every field (:mod:`prefekf.data.datasets.d4rl_hdf5`),
   cached as ``<cache>/datasets/NAME-pixels-seed{seed}-n{num_frames}-{size}px-p{version}.hdf5``
   and reused while every checksum matches.

Rendering runs on the CPU (``MUJOCO_GL=egl``, Mesa), once per task: measured 41.2 s for
the 10,000 frames at 84 px (about 4 ms a frame) in a cold run, 63.3 s for the whole first
load with the state task generated too (BENCHMARKS.md, "Pixels").
"""

from __future__ import annotations

import dataclasses
import logging
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np

from .base import DatasetError
from .cache import cache_root, check_cache_file
from .d4rl_hdf5 import load_d4rl_hdf5, write_d4rl_hdf5

__all__ = ["PIXEL_TASKS", "PIXEL_RECIPE_VERSION", "PixelRecipe", "pixel_cached_path", "select_windows", "render_states",
           "generate_pixel_task", "load_pixel_task"]

log = logging.getLogger(__name__)

PIXEL_RECIPE_VERSION = 1
PIXELS_FIELD = "infos/pixels"


@dataclass(frozen=True)
class PixelRecipe:
    """How a pixel task is made from a state task (module docstring)."""

    state_task: str
    env_id: str
    description: str
    num_frames: int = 10_000
    window: int = 200
    size: int = 84
    track_body: int = 1
    distance: float = 3.0
    elevation: float = -15.0
    azimuth: float = 90.0


PIXEL_TASKS: dict[str, PixelRecipe] = {
    "halfcheetah-mixed-pixels": PixelRecipe("halfcheetah-mixed", "HalfCheetah-v5",
                                            "84x84 camera frames of 10,000 halfcheetah-mixed steps (the state task's reward)"),
    "walker2d-mixed-pixels": PixelRecipe("walker2d-mixed", "Walker2d-v5",
                                         "84x84 camera frames of 10,000 walker2d-mixed steps (the state task's reward)",
                                         distance=3.5, elevation=-10.0),
}


def pixel_cached_path(name: str, *, seed: int = 0, cache_dir: str | os.PathLike[str] | None = None) -> Path:
    r = PIXEL_TASKS[name]
    fname = f"{name}-seed{int(seed)}-n{r.num_frames}-{r.size}px-p{PIXEL_RECIPE_VERSION}.hdf5"
    return cache_root(cache_dir) / "datasets" / fname


def select_windows(starts: np.ndarray, lengths: np.ndarray, recipe: PixelRecipe, seed: int) -> list[tuple[int, int, int]]:
    """``(trajectory, first row, length)`` of every window (recipe step 1)."""
    rng = np.random.default_rng([int(seed), 0x91C5])
    out, total = [], 0
    for t in rng.permutation(starts.size).tolist():
        n = int(min(recipe.window, lengths[t], recipe.num_frames - total))
        if n < 2:
            continue
        off = int(rng.integers(0, int(lengths[t]) - n + 1))
        out.append((t, int(starts[t]) + off, n))
        total += n
        if total >= recipe.num_frames:
            break
    return out


class _Camera:
    """The recipe's offscreen renderer (recipe step 2)."""

    def __init__(self, recipe: PixelRecipe, nq: int, nv: int):
        import gymnasium as gym
        import mujoco

        env = gym.make(recipe.env_id)
        self.mujoco, self.model = mujoco, env.unwrapped.model
        env.close()
        if (self.model.nq, self.model.nv) != (nq, nv):
            raise DatasetError(f"{recipe.env_id}: the stored states have {nq} + {nv} columns, the model {self.model.nq} + {self.model.nv}")
        self.data = mujoco.MjData(self.model)
        self.renderer = mujoco.Renderer(self.model, recipe.size, recipe.size)
        self.renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
        self.renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
        cam = mujoco.MjvCamera()
        cam.type = mujoco.mjtCamera.mjCAMERA_TRACKING
        cam.trackbodyid, cam.distance = recipe.track_body, recipe.distance
        cam.elevation, cam.azimuth = recipe.elevation, recipe.azimuth
        self.camera = cam

    def __call__(self, qpos: np.ndarray, qvel: np.ndarray) -> np.ndarray:
        self.data.qpos[:], self.data.qvel[:] = qpos, qvel
        self.mujoco.mj_forward(self.model, self.data)
        self.renderer.update_scene(self.data, camera=self.camera)
        return self.renderer.render()

    def close(self) -> None:
        self.renderer.close()


def render_states(recipe: PixelRecipe, qpos: np.ndarray, qvel: np.ndarray,
                  progress: Callable[[int, int], None] | None = None) -> np.ndarray:
    """Frames uint8 ``[T, size, size, 3]`` of the simulator states ``qpos [T, nq]``,
    ``qvel [T, nv]`` (recipe step 2); ``progress(done, total)`` every 100 frames."""
    cam = _Camera(recipe, qpos.shape[1], qvel.shape[1])
    out = np.empty((qpos.shape[0], recipe.size, recipe.size, 3), np.uint8)
    try:
        for i in range(qpos.shape[0]):
            out[i] = cam(qpos[i], qvel[i])
            if progress is not None and (i + 1) % 100 == 0:
                progress(i + 1, qpos.shape[0])
    finally:
        cam.close()
    return out


def _subset(arrays: dict[str, np.ndarray], windows: list[tuple[int, int, int]]) -> dict[str, np.ndarray]:
    rows = np.concatenate([np.arange(s, s + n) for _, s, n in windows]).astype(np.int64)
    ends = np.cumsum([n for _, _, n in windows]) - 1
    terminals = np.asarray(arrays["terminals"], bool)[rows]
    timeouts = np.zeros(rows.size, bool)
    timeouts[ends] = ~terminals[ends]
    terminals[np.setdiff1d(np.arange(rows.size), ends)] = False  # a window ends at its last step
    out = {k: np.asarray(arrays[k])[rows] for k in ("observations", "actions", "rewards", "next_observations", "infos/qpos",
                                                   "infos/qvel")}
    return {**out, "terminals": terminals, "timeouts": timeouts, "infos/source_rows": rows}


def generate_pixel_task(name: str, *, seed: int = 0, cache_dir: str | os.PathLike[str] | None = None, force: bool = False,
                        progress: Callable[[int, int], None] | None = None) -> Path:
    """Render (once) and cache a built-in pixel task; returns the file's path."""
    from .mujoco_generated import generate_mujoco
    from .d4rl_hdf5 import _open_hdf5

    recipe = PIXEL_TASKS[name]
    path = pixel_cached_path(name, seed=seed, cache_dir=cache_dir)
    if path.is_file() and not force:
        try:
            load_d4rl_hdf5(path, name=name, verify_checksum=True)
            return path
        except DatasetError as exc:
            log.warning("cached pixel task %s is stale or damaged (%s); rendering it again", path, exc)
    check_cache_file(path)
    src = generate_mujoco(recipe.state_task, seed=seed, cache_dir=cache_dir)
    state = load_d4rl_hdf5(src, name=recipe.state_task, verify_checksum=True)
    with _open_hdf5(src) as f:
        arrays = {k: np.asarray(f[k][()]) for k in ("observations", "actions", "rewards", "terminals", "next_observations",
                                                    "infos/qpos", "infos/qvel")}
    windows = select_windows(state.starts, state.lengths, recipe, seed)
    sub = _subset(arrays, windows)
    t0 = time.perf_counter()
    frames = render_states(recipe, sub["infos/qpos"], sub["infos/qvel"], progress)
    md = {**{k: v for k, v in state.metadata.items() if k in ("env_id", "recipe_version", "max_episode_steps")},
          "name": name, "kind": "generated-pixels", "env_id": recipe.env_id, "pixel_recipe_version": PIXEL_RECIPE_VERSION,
          "pixel_recipe": dataclasses.asdict(recipe), "seed": int(seed), "source_task": recipe.state_task,
          "source_path": str(src), "num_windows": len(windows), "render_seconds": time.perf_counter() - t0,
          "description": recipe.description}
    write_d4rl_hdf5(path, sub["observations"], sub["actions"], sub["rewards"], sub["terminals"], sub["timeouts"],
                    qpos=sub["infos/qpos"], qvel=sub["infos/qvel"], next_observations=sub["next_observations"], metadata=md,
                    extra_fields={PIXELS_FIELD: frames, "infos/source_rows": sub["infos/source_rows"]})
    log.info("rendered %s: %d frames in %.0f s", name, frames.shape[0], md["render_seconds"])
    return path


def load_pixel_task(name: str, *, seed: int = 0, cache_dir: str | os.PathLike[str] | None = None,
                    progress: Callable[[int, int], None] | None = None) -> Any:
    """The built-in pixel task as an :class:`~prefekf.data.datasets.images.ImageDataset`
    with its state twin (rendered and cached on first use)."""
    from .images import ArrayFrames, ImageDataset

    path = generate_pixel_task(name, seed=seed, cache_dir=cache_dir, progress=progress)
    ds = load_d4rl_hdf5(path, name=name, verify_checksum=True)
    import h5py

    with h5py.File(path, "r") as f:
        frames = np.asarray(f[PIXELS_FIELD][()])
    md = {**ds.metadata, "cache_path": str(path), "frame_dt": _frame_dt(PIXEL_TASKS[name].env_id)}
    return ImageDataset(name=name, observations=ds.observations, rewards=ds.rewards, starts=ds.starts, lengths=ds.lengths,
                        kind="generated-pixels", source=f"builtin:{name}", metadata=md, frames=ArrayFrames(frames))


def _frame_dt(env_id: str) -> float:
    from .mujoco_rewards import MUJOCO_SPECS

    return float(MUJOCO_SPECS[env_id].dt)
