"""A task on image data: pairs and labels as on state data, the image model's warm-up, the
frozen backbone, and the embeddings the filter works on (paper appendix "Reward learning
from pixel data").

:func:`prepare_image_task` (for the conv model, :func:`~prefekf.learning.image_config.uses_frames`):

1. draws and labels the pool, warm-up and test pairs exactly as on state data
   (:func:`~prefekf.learning.task.draw_queries`: same seed, same pairs, same labels);
2. starts the encoder (:func:`~prefekf.learning.image_pretrain.initial_encoder`) and, with
   ``finetune_steps`` > 0, fine-tunes the whole model on the warm-up pairs
   (:func:`~prefekf.learning.image_finetune.cached_finetune`); with ``head_fit``
   finetuned (the default, the paper's) θ* is the fine-tuned head, with warmup there is
   no θ* yet: the EKF fits its own on the embeddings (its state-data warm-up);
3. freezes the backbone and embeds, once, every frame a pool, warm-up or test pair
   touches: ``Task.states`` is then ``[T, E]`` embeddings (zeros on rows no pair touches)
   with an identity normalisation, and from here on the run is the state tasks' code path
   on embeddings — the head is the reward MLP every posterior method filters, samples and
   scores (amortised scoring included);
4. with ``pooling="mean"`` (the paper's measurement), replaces each segment by one row
   holding its mean embedding, so that a pair is two one-row segments and the head is
   applied once per segment (segment length 1 in the loop; β = 1 by default).

PreferenceEKF then runs in a subspace of the head's parameters around θ*
(:class:`~prefekf.maths.reward_model.FittedMLP` for the fine-tuned head); the ensemble's members and dropout's
network are fresh heads (independent LeCun-normal initialisations) trained on the
embedded warm-up as on state data, and every member shares the one frozen backbone.
Laplace and last-layer MCMC are refused on image data (the paper leaves them out for cost).
"""

from __future__ import annotations

import time
from typing import Any, Callable, NamedTuple

import numpy as np

from ..common.fields import ConfigError
from ..data.datasets.images import ImageDataset
from ..data.pairs import Normalizer, QuerySet, covered_rows
from ..maths.image_encoder import make_encoder
from ..maths.image_model import ImageRewardModel
from ..maths.reward_model import RewardMLP
from .config import RunConfig
from .image_finetune import cached_finetune, embed_rows
from .image_pretrain import initial_encoder
from .task import Task, covered_trajectories, draw_queries

__all__ = ["ImageTaskInfo", "IMAGE_METHODS", "build_image_model", "prepare_image_task", "pooled_task", "check_image_method",
           "check_image_method_early"]

#: Methods that run on image data.
IMAGE_METHODS = ("ekf", "ensemble", "dropout")
Progress = Callable[[str, int, int], None]


class ImageTaskInfo(NamedTuple):
    """What an image task adds to :class:`Task`: the image model, the frozen encoder's
    parameters, θ* (the fine-tuned head; None without fine-tuning or with ``head_fit`` warmup) and the record written
    under ``resolved.image``."""

    model: ImageRewardModel
    encoder_params: dict[str, np.ndarray]
    theta_star: np.ndarray | None
    record: dict[str, Any]


def check_image_method(config: RunConfig) -> None:
    if config.method.name not in IMAGE_METHODS:
        raise ConfigError(f"method={config.method.name}: not available on image data (the paper leaves Laplace and "
                          f"last-layer MCMC out for cost); use one of {', '.join(IMAGE_METHODS)}")


def check_image_method_early(config: RunConfig) -> None:
    """:func:`check_image_method` before any data are loaded or rendered, where the dataset
    is image data by its name or path alone (:func:`~prefekf.data.datasets.is_image_source`)
    and the run would learn from its frames (not ``--model mlp``, the state twin)."""
    from ..data.datasets import is_image_source

    if config.method.name in IMAGE_METHODS or config.image.model == "mlp":
        return
    if is_image_source(config.task.dataset):
        check_image_method(config)


def build_image_model(config: RunConfig, frame_shape: tuple[int, int, int]) -> ImageRewardModel:
    """Encoder + head + pooling of a config, for frames of ``frame_shape`` (H, W, 3)."""
    im = config.image
    if frame_shape[0] != frame_shape[1]:
        raise ConfigError(f"{config.task.dataset}: frames are {frame_shape[0]}x{frame_shape[1]}; the encoders take square frames")
    try:
        encoder = make_encoder(im.encoder, frame_stack=im.frame_stack, image_size=frame_shape[0],
                               channels=im.encoder_channels, embed_dim=im.embed_dim)
        encoder.flops()  # raises for frames too small for the convolutions
    except ValueError as e:
        raise ConfigError(f"image.encoder={im.encoder}: {e}") from None
    head = RewardMLP(obs_dim=encoder.embed_dim, hidden=config.model.hidden, activation=config.model.activation)
    return ImageRewardModel(encoder, head, im.pooling)


def pooled_task(task: Task) -> Task:
    """Step 4 of the module docstring: one row per segment start holding the segment's mean
    embedding; every segment becomes that one row."""
    e = task.states.astype(np.float64)
    csum = np.concatenate([np.zeros((1, e.shape[1])), np.cumsum(e, axis=0)])
    states = np.zeros_like(task.states)

    def one_row(qs: QuerySet) -> QuerySet:
        for start, length in ((qs.a_start, qs.a_len), (qs.b_start, qs.b_len)):
            states[start] = ((csum[start + length] - csum[start]) / length[:, None]).astype(np.float32)
        ones = np.ones(qs.size, np.int64)
        return qs._replace(a_len=ones, b_len=ones.copy())

    pool, warm, test = one_row(task.pool), one_row(task.warmup), one_row(task.test)
    return Task(**{**task.__dict__, "states": states, "pool": pool, "warmup": warm, "test": test, "max_len": 1})


def prepare_image_task(config: RunConfig, ds: ImageDataset, *, progress: Progress | None = None) -> Task:
    """The task of a conv-model run on image data (module docstring); ``config`` is the
    effective config (:func:`~prefekf.learning.image_config.image_defaults` applied)."""
    from .loop import resolve_beta

    check_image_method(config)
    tc, im = config.task, config.image
    q = draw_queries(config, ds)
    warm, pool = q.warmup(tc.warmup), q.pool(tc.warmup)
    model = build_image_model(config, ds.frame_shape)
    beta = resolve_beta(config, 1 if im.pooling == "mean" else q.mode.max_len)
    t0 = time.perf_counter()
    enc_params, record = initial_encoder(im, model.encoder, ds, progress)
    timing = {"encoder_init_s": time.perf_counter() - t0}
    theta_star = None
    if im.finetune_steps > 0 and warm.size > 0:
        t0 = time.perf_counter()
        params, ft_record = cached_finetune(config.seed, model, enc_params, record, ds, warm, q.both_y[: tc.warmup], q.mode.max_len,
                                            im, beta, progress)
        enc_params = params["encoder"]
        if im.head_fit == "finetuned":
            theta_star = np.asarray(params["head"], np.float32)
        record = {**record, **ft_record}
        timing["finetune_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    rows = covered_rows(ds.num_states, [warm, pool, q.test])
    cb = (lambda d, n: progress("embedding frames", d, n)) if progress is not None else None
    states = np.zeros((ds.num_states, model.encoder.embed_dim), np.float32)
    states[rows] = embed_rows(model, enc_params, ds, rows, im.embed_chunk, cb)
    timing["embed_s"] = time.perf_counter() - t0
    E = model.encoder.embed_dim
    record = {**record, "encoder": im.encoder, "embed_dim": E, "frame_stack": im.frame_stack, "pooling": im.pooling,
              "frame_shape": list(ds.frame_shape), "segment_frames": q.mode.max_len, "encoder_flops": int(model.encoder.flops()), "frames_embedded": int(rows.size),
              "head_params": model.head.num_params, "finetune_beta": beta,
              "head_fit": "finetuned" if theta_star is not None else "warmup", "timing": timing}
    info = ImageTaskInfo(model, {k: np.asarray(v) for k, v in enc_params.items()}, theta_star, record)
    task = Task(dataset=ds, mode=q.mode.name, max_len=q.mode.max_len, normalizer=Normalizer(np.zeros(E, np.float32),
                np.ones(E, np.float32)), states=states, pool=pool, pool_y=q.both_y[tc.warmup:], warmup=warm,
                warmup_y=q.both_y[: tc.warmup], test=q.test, test_y=q.test_y, flip_rate=q.flip_rate,
                train_traj=covered_trajectories(q.both) if tc.test_split == "pairs" else q.train_traj,
                test_traj=covered_trajectories(q.test) if tc.test_split == "pairs" else q.test_traj, test_split=tc.test_split,
                image=info)
    return pooled_task(task) if im.pooling == "mean" else task
