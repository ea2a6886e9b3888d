"""What the person sees of a segment.

- **Video of the stored frames** for image data (each segment's own frames, looping).
- **Video** when the dataset file holds the simulator state (``infos/qpos``,
  ``infos/qvel``: the built-in MuJoCo tasks and D4RL MuJoCo files) and its environment is
  known: the states are set one by one on the environment's MuJoCo model and rendered
  offscreen (``MUJOCO_GL=egl``, shadows and reflections off, a camera tracking the body),
  then encoded as WebM/VP8 (PyAV), which Chromium and Firefox play. The frame rate is the
  environment's control rate (1/dt, 20 fps for HalfCheetah), so a clip plays in real time
  at 1×.
- **Plot** otherwise (SOAR, plain HDF5 files): the state features over time as JSON, drawn
  by the page as synchronised line plots, with the task text.
- **Maze** for the Maze2D tasks (media kind ``maze``, with or without rendering): a
  top-down plot of the maze with the segment's path and goal, as JSON
  (:mod:`prefekf.app.maze_media`).

Videos are rendered lazily — only for segments that are asked (or likely to be asked
next: :meth:`Media.prerender`) — by one thread that owns the OpenGL context, and cached
on disk (``<cache>/media/<dataset fingerprint>-<size>px/<start>-<length>.webm``), so a
restart or a second store on the same data reuses them.
"""

from __future__ import annotations

import logging
import os
import queue
import re
import threading
from concurrent.futures import Future
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from ..data.datasets import TrajectoryDataset, cache_root
from .maze_media import MAZE_TASK_TEXT, maze_view
from .records import Segment

__all__ = ["Media", "VideoSource", "video_source", "MEDIA_NAME"]

log = logging.getLogger(__name__)

#: Environment ids guessed from a file or dataset name when its metadata names none.
_ENV_GUESS = (("halfcheetah", "HalfCheetah-v5"), ("hopper", "Hopper-v5"), ("walker", "Walker2d-v5"), ("ant", "Ant-v5"),
              ("humanoid", "Humanoid-v5"), ("swimmer", "Swimmer-v5"))
MEDIA_NAME = re.compile(r"(\d{1,12})-(\d{1,6})\.(webm|json)")
_MAX_FRAMES = 2000


class VideoSource(NamedTuple):
    path: Path     # the HDF5 file with infos/qpos and infos/qvel
    env_id: str


#: The video source of an image dataset: its own frames, no rendering.
STORED_FRAMES = "stored-frames"


def video_source(ds: TrajectoryDataset) -> tuple[VideoSource | None, str]:
    """Where a dataset's simulator states are (or, for image data, its frames), or None and
    the reason."""
    md = ds.metadata
    if getattr(ds, "frames", None) is not None:
        return VideoSource(Path(md.get("cache_path") or md.get("path") or ds.source or "."), STORED_FRAMES), ""
    if "infos/qpos" not in md.get("optional_fields", ()) or "infos/qvel" not in md.get("optional_fields", ()):
        return None, "the dataset has no infos/qpos and infos/qvel"
    path = md.get("cache_path") or md.get("path")
    if not path or not Path(path).is_file():
        return None, "the dataset file is not known"
    env_id = md.get("env_id") or (md.get("attrs") or {}).get("env_id")
    if not env_id:
        text = f"{ds.name} {Path(path).name}".lower()
        env_id = next((e for key, e in _ENV_GUESS if key in text), None)
    if not env_id:
        return None, "no environment id in the dataset's metadata and none guessed from its name"
    return VideoSource(Path(path), str(env_id)), ""


class _StoredFrames:
    """Clips of an image dataset's own frames (docs/pixels.md), scaled up by a whole factor
    (nearest neighbour) to about ``size`` pixels; the frame rate is the data's
    (``frame_dt`` in its metadata, else 20 fps)."""

    def __init__(self, ds: TrajectoryDataset, size: int):
        self.ds, self.dt = ds, float(ds.metadata.get("frame_dt") or 0.05)
        self.scale = max(1, int(round(size / max(1, ds.frames.shape[1]))))

    def frames(self, seg: Segment) -> np.ndarray:
        out = self.ds.frames.read(np.arange(seg.start, seg.start + seg.length))
        out = np.repeat(np.repeat(out, self.scale, axis=1), self.scale, axis=2)
        return out[:, : out.shape[1] // 2 * 2, : out.shape[2] // 2 * 2]  # yuv420p needs even sizes

    def close(self) -> None:
        pass


class _Renderer:
    """The MuJoCo side (created in the render thread, which owns the GL context)."""

    def __init__(self, src: VideoSource, size: int):
        import gymnasium as gym
        import h5py
        import mujoco

        env = gym.make(src.env_id)
        u = env.unwrapped
        self.mujoco, self.model, self.dt = mujoco, u.model, float(u.dt)
        self.data = mujoco.MjData(self.model)
        cam_cfg = dict(getattr(getattr(u, "mujoco_renderer", None), "default_cam_config", None) or {})
        env.close()
        self.file = h5py.File(src.path, "r")
        self.qpos, self.qvel = self.file["infos/qpos"], self.file["infos/qvel"]
        if self.qpos.shape[1] != self.model.nq or self.qvel.shape[1] != self.model.nv:
            raise ValueError(f"{src.path}: infos/qpos has {self.qpos.shape[1]} columns, {src.env_id} has nq={self.model.nq}")
        self.renderer = mujoco.Renderer(self.model, size, size)
        self.renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
        self.renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
        cam = mujoco.MjvCamera()
        cam.type = mujoco.mjtCamera.mjCAMERA_TRACKING
        cam.trackbodyid = int(cam_cfg.get("trackbodyid", 1))
        cam.distance = float(cam_cfg.get("distance", 4.0))
        cam.elevation = float(cam_cfg.get("elevation", -20.0))
        cam.azimuth = float(cam_cfg.get("azimuth", 90.0))
        self.camera, self.size = cam, size

    def frames(self, seg: Segment) -> np.ndarray:
        qp = self.qpos[seg.start: seg.start + seg.length]
        qv = self.qvel[seg.start: seg.start + seg.length]
        out = np.empty((seg.length, self.size, self.size, 3), np.uint8)
        for i in range(seg.length):
            self.data.qpos[:], self.data.qvel[:] = qp[i], qv[i]
            self.mujoco.mj_forward(self.model, self.data)
            self.renderer.update_scene(self.data, camera=self.camera)
            out[i] = self.renderer.render()
        return out

    def close(self) -> None:
        self.renderer.close()
        self.file.close()


def encode_webm(frames: np.ndarray, fps: float, path: Path) -> None:
    """Frames ``[n, H, W, 3]`` uint8 → a WebM/VP8 file (written to a temporary name, then
    moved into place)."""
    import av

    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}-{threading.get_ident()}")
    container = av.open(str(tmp), "w", format="webm")
    try:
        stream = container.add_stream("libvpx", rate=max(1, int(round(fps))))
        stream.width, stream.height, stream.pix_fmt = frames.shape[2], frames.shape[1], "yuv420p"
        stream.bit_rate = 400_000
        # libvpx's fastest settings: one thread, no look-ahead (≈ 60 ms for 50 frames at 240 px,
        # against seconds at cpu-used 8); the clips stay sharp at this size
        stream.options = {"deadline": "realtime", "cpu-used": "16", "threads": "1", "lag-in-frames": "0"}
        for f in frames:
            for packet in stream.encode(av.VideoFrame.from_ndarray(f, format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
    finally:
        container.close()
    os.replace(tmp, path)


class Media:
    """Media of a dataset's segments (see the module docstring). ``render=False`` forces
    plots (no MuJoCo, no video)."""

    def __init__(self, ds: TrajectoryDataset, fingerprint: str, *, render: bool = True, size: int = 240,
                 cache_dir: str | os.PathLike | None = None):
        self.ds, self.size = ds, int(size)
        src, why = video_source(ds) if render else (None, "rendering switched off")
        self.maze = maze_view(ds)
        if self.maze is not None:
            src, why = None, "a Maze2D task: a top-down plot of the maze"
        self.source, self.reason = src, why
        self.kind = "video" if src is not None else ("maze" if self.maze is not None else "plot")
        self.dir = Path(cache_dir) if cache_dir is not None else cache_root() / "media" / f"{fingerprint[:16]}-{self.size}px"
        obs = ds.observations
        self._lo, self._hi = np.percentile(obs, 1, axis=0), np.percentile(obs, 99, axis=0)
        md = ds.metadata
        self.task_text = str(md.get("canonical_task") or md.get("task") or md.get("description") or ds.name)
        if self.maze is not None:
            self.task_text = MAZE_TASK_TEXT
        names = md.get("proprio_fields") or md.get("observation_names")
        self.feature_names = list(names) if names and len(names) == ds.obs_dim else [f"s{i}" for i in range(ds.obs_dim)]
        self.fps = 20.0
        self._jobs: queue.PriorityQueue = queue.PriorityQueue()
        self._futures: dict[Segment, Future] = {}
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self._count = self._generation = 0
        if self.kind == "video":
            # headless rendering; MuJoCo reads this when it is first imported (prefekf annotate
            # sets it before anything imports MuJoCo)
            os.environ.setdefault("MUJOCO_GL", "egl")
            self.dir.mkdir(parents=True, exist_ok=True)
            self._ready = threading.Event()
            self._thread = threading.Thread(target=self._run, name="prefekf-render", daemon=True)
            self._thread.start()
            self._ready.wait(60)

    # -- names
    @property
    def ext(self) -> str:
        return "webm" if self.kind == "video" else "json"

    def name(self, seg: Segment) -> str:
        return f"{seg.start}-{seg.length}.{self.ext}"

    def parse(self, name: str) -> Segment | None:
        """The segment a media file name stands for, or None if it is not one of this
        dataset's segments (inside one trajectory, at most 2,000 steps)."""
        m = MEDIA_NAME.fullmatch(name)
        if m is None or m.group(3) != self.ext:
            return None
        start, length = int(m.group(1)), int(m.group(2))
        starts, lengths = self.ds.starts, self.ds.lengths
        traj = int(np.searchsorted(starts, start, side="right")) - 1
        if traj < 0 or length < 1 or length > _MAX_FRAMES or start + length > starts[traj] + lengths[traj]:
            return None
        return Segment(traj, start, length)

    # -- plots
    def plot(self, seg: Segment) -> dict[str, Any]:
        if self.maze is not None:
            return self.maze.segment(seg)
        x = self.ds.observations[seg.start: seg.start + seg.length]
        span = np.where(self._hi > self._lo, self._hi - self._lo, 1.0)
        scaled = np.clip((x - self._lo) / span, -0.25, 1.25)
        return {"kind": "plot", "start": seg.start, "length": seg.length, "fps": self.fps, "task": self.task_text,
                "features": self.feature_names, "values": np.round(scaled.T, 4).tolist()}

    # -- videos
    def video(self, seg: Segment, timeout: float = 120.0) -> Path:
        """The segment's WebM file, rendered now if it is not cached."""
        path = self.dir / self.name(seg)
        if path.is_file():
            return path
        return self._submit(seg, 0).result(timeout)

    def prerender(self, segments: list[Segment], rank: int = 0) -> None:
        """Render these in the background, after any requested video: ``rank`` 0 for the
        query now shown (it starts a new generation: older prerenders not begun are
        dropped), 1 for the likeliest next query; higher ranks are not worth the CPU the
        passes need."""
        if self.kind != "video" or rank > 1:
            return
        with self._lock:
            if rank == 0:
                self._generation += 1
        for seg in segments:
            if not (self.dir / self.name(seg)).is_file():
                self._submit(seg, 1 + rank)

    def _submit(self, seg: Segment, priority: int) -> Future:
        with self._lock:
            fut = self._futures.get(seg)
            if fut is None or (fut.done() and fut.exception() is not None):
                fut = self._futures[seg] = Future()
            self._count += 1
            self._jobs.put((priority, self._count, seg, fut, self._generation))
            return fut

    def _run(self) -> None:
        try:
            renderer = _StoredFrames(self.ds, self.size) if self.source.env_id == STORED_FRAMES else _Renderer(self.source, self.size)
            self.fps = 1.0 / renderer.dt
        except Exception as e:  # no EGL, unknown env, mismatched file: fall back to plots
            log.warning("video rendering unavailable (%s); showing plots of the state features instead", e)
            self.kind, self.reason = "plot", f"rendering failed: {e}"
            self._ready.set()
            return
        self._ready.set()
        while True:
            priority, _, seg, fut, generation = self._jobs.get()
            if seg is None:
                renderer.close()
                return
            if fut.done() or (priority > 0 and generation < self._generation):
                continue  # done, or a prerender for a query that is no longer next
            path = self.dir / self.name(seg)
            try:
                if not path.is_file():
                    encode_webm(renderer.frames(seg), self.fps, path)
                fut.set_result(path)
            except Exception as e:
                log.error("rendering %s failed: %r", path.name, e)
                fut.set_exception(e)

    def close(self) -> None:
        if self._thread is not None and self._thread.is_alive():
            self._jobs.put((-1, -1, None, None, 0))
            self._thread.join(timeout=30)
