"""Runs on image data: preparing the task, the frozen backbone in the run directory, the
learned reward of frames, and its quality (docs/pixels.md).

- :func:`prepare_data_task`: the effective config (image defaults,
  :func:`~prefekf.learning.image_config.image_defaults`) and the task — the image task for
  the conv model, the state task otherwise (``--model mlp`` on a built-in pixel task: its
  state twin) — and the ``resolved.image`` record.
- ``encoder.npz`` (:func:`encoder_arrays` / :func:`read_encoder`): the frozen backbone's
  parameters under their names and ``meta_json`` (the encoder's settings); with
  ``posterior.npz`` (the head's posterior, the layout of every run) it is the whole model.
- :class:`FrameReward`: frames ``uint8 [T, H, W, 3]`` of consecutive steps (``episode_starts``
  marks where an episode begins; default one episode) → per-frame rewards ``(mean [T], std
  [T])`` over M posterior heads drawn once, on the frozen backbone's embeddings.
- :func:`image_reward_quality`: the state runs' reward quality (correlations on the test
  pairs' segments, EPIC for the built-in pixel tasks, from their stored simulator states)
  with the reward of each step's frame stack.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from ..common.fields import ConfigError
from ..data.datasets.images import ImageDataset, is_image_dataset
from ..data.pairs import covered_rows
from ..learning.config import RunConfig
from ..learning.image_config import image_defaults, uses_frames
from ..learning.image_finetune import embed_rows
from ..learning.image_task import ImageTaskInfo, build_image_model, prepare_image_task
from ..learning.task import Task, prepare_task
from ..maths.evaluation.reward_metrics import pearson, segment_returns, spearman
from .rundir import RunDirError, load_arrays

__all__ = ["prepare_data_task", "encoder_arrays", "read_encoder", "FrameReward", "image_reward_quality"]


def prepare_data_task(config: RunConfig, ds: Any, progress: Callable[[str, int, int], None] | None = None, *,
                      recorded: dict[str, Any] | None = None) -> tuple[RunConfig, Task, dict[str, Any] | None]:
    """``(effective config, task, resolved.image or None)`` (module docstring); ``recorded``:
    a resumed run's recorded image defaults (:func:`~prefekf.learning.image_config.image_defaults`)."""
    image = is_image_dataset(ds)
    effective, applied = image_defaults(config, image, recorded)
    if not image:
        uses_frames(config, False)  # --model conv on state data is refused
        return config, prepare_task(config, ds), None
    if uses_frames(effective, True):
        task = prepare_image_task(effective, ds, progress=progress)
        return effective, task, {"model": "conv", **task.image.record, "defaults_applied": applied}
    if not ds.has_state:
        raise ConfigError(f"model=mlp: {config.task.dataset} holds frames only, no state vectors; use --model conv")
    return effective, prepare_task(effective, ds), {"model": "mlp", "defaults_applied": applied}


def encoder_arrays(task: Task, config: RunConfig) -> dict[str, np.ndarray]:
    """The arrays of ``encoder.npz``."""
    info: ImageTaskInfo = task.image
    meta = {"encoder": config.image.encoder, "frame_stack": config.image.frame_stack, "pooling": config.image.pooling,
            "encoder_channels": list(config.image.encoder_channels), "embed_dim": config.image.embed_dim,
            "frame_shape": list(task.dataset.frame_shape)}
    return {**{f"encoder/{k}": np.asarray(v) for k, v in info.encoder_params.items()},
            "meta_json": np.frombuffer(json.dumps(meta).encode(), np.uint8)}


def read_encoder(path: Path, config: RunConfig) -> tuple[Any, dict[str, np.ndarray], tuple[int, int, int]]:
    """``(image model, encoder parameters, frame shape)`` of a run's ``encoder.npz``,
    checked against the encoder the config builds (RunDirError naming the array)."""
    arrays = load_arrays(path)
    try:
        meta = json.loads(bytes(arrays["meta_json"]).decode())
        shape = tuple(int(s) for s in meta["frame_shape"])
    except (KeyError, ValueError, TypeError) as e:
        raise RunDirError(f"{path}: array 'meta_json' is missing or not the encoder's settings ({e})") from None
    model = build_image_model(config, shape)
    template = jax.eval_shape(model.encoder.init, jax.random.key(0))
    params = {k[len("encoder/"):]: v for k, v in arrays.items() if k.startswith("encoder/")}
    for name, ref in template.items():
        a = params.get(name)
        if a is None or a.shape != tuple(ref.shape) or not np.all(np.isfinite(a)):
            raise RunDirError(f"{path}: array 'encoder/{name}' is missing, damaged or not {list(ref.shape)}; rerun with --overwrite")
    return model, params, shape


class FrameReward:
    """The learned reward of frames (module docstring)."""

    def __init__(self, image_model: Any, encoder_params: dict[str, Any], head: Any, thetas: jax.Array, chunk: int = 256):
        self.image_model, self.params, self.chunk = image_model, encoder_params, chunk
        self.frame_shape = None
        self._head = jax.jit(lambda th, e: (lambda r: (jnp.mean(r, 0), jnp.std(r, 0)))(
            jax.lax.map(lambda t: head.reward(t, e), th)))
        self.thetas = thetas

    def embeddings(self, frames: np.ndarray, episode_starts: np.ndarray | None = None) -> np.ndarray:
        from ..data.datasets.images import ArrayFrames

        T = frames.shape[0]
        starts = np.asarray([0] if episode_starts is None else episode_starts, np.int64)
        ds = ImageDataset(name="frames", observations=np.zeros((T, 0), np.float32), rewards=None, starts=starts,
                          lengths=np.diff(np.concatenate([starts, [T]])), frames=ArrayFrames(frames))
        return embed_rows(self.image_model, self.params, ds, np.arange(T), self.chunk)

    def from_embeddings(self, e: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        mean, std = self._head(self.thetas, jnp.asarray(e))
        return np.asarray(mean, np.float32), np.asarray(std, np.float32)

    def of_dataset(self, ds: ImageDataset) -> tuple[np.ndarray, np.ndarray]:
        """Per-step rewards ``(mean [T], std [T])`` of every step of an image dataset."""
        return self.from_embeddings(embed_rows(self.image_model, self.params, ds, np.arange(ds.num_states), self.chunk))

    def __call__(self, frames: np.ndarray, episode_starts: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        frames = np.asarray(frames)
        if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8:
            raise ValueError(f"frames have shape {frames.shape} and dtype {frames.dtype}; the reward takes uint8 [T, H, W, 3]")
        return self.from_embeddings(self.embeddings(frames, episode_starts))


def row_rewards(reward: FrameReward, ds: ImageDataset, rows: np.ndarray) -> np.ndarray:
    """The posterior-mean reward of the given rows' frame stacks."""
    e = embed_rows(reward.image_model, reward.params, ds, rows, reward.chunk)
    return reward.from_embeddings(e)[0].astype(np.float64)


def image_reward_quality(key: jax.Array, reward: FrameReward, ds: ImageDataset, task: Task) -> dict[str, Any]:
    """Reward quality of a frame reward on ``task``'s test pairs (module docstring)."""
    keys = ("epic", "reward_pearson", "segment_return_pearson", "segment_return_spearman")
    if ds.rewards is None or task.mode != "segments" or task.test.size == 0:
        return {k: None for k in keys}
    L = int(task.image.record.get("segment_frames", task.max_len)) if task.image is not None else task.max_len
    test = task.test._replace(a_len=np.full(task.test.size, L), b_len=np.full(task.test.size, L))
    rows = covered_rows(ds.num_states, [test])
    learned = np.zeros(ds.num_states, np.float64)
    learned[rows] = row_rewards(reward, ds, rows)
    starts, lengths = np.concatenate([test.a_start, test.b_start]), np.concatenate([test.a_len, test.b_len])
    true = np.asarray(ds.rewards, np.float64)
    ret_l, ret_t = segment_returns(learned, starts, lengths), segment_returns(true, starts, lengths)
    fin = lambda x: None if x is None or not np.isfinite(x) else float(x)  # noqa: E731
    out = {"reward_pearson": fin(pearson(learned[rows], true[rows])), "segment_return_pearson": fin(pearson(ret_l, ret_t)),
           "segment_return_spearman": fin(spearman(ret_l, ret_t)), "epic": None}
    path, env_id = ds.metadata.get("cache_path") or ds.metadata.get("path"), ds.metadata.get("env_id")
    if ds.has_state and path and env_id:
        from ..data.datasets.mujoco_rewards import epic_rows_to_true_reward

        everything = row_rewards(reward, ds, np.arange(ds.num_states))
        out["epic"] = fin(epic_rows_to_true_reward(key, everything, path, env_id=str(env_id)))
    return {k: out[k] for k in keys}
