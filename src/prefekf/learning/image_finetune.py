"""The image model's warm-up fine-tuning, and embedding frames with the frozen backbone
(paper appendix "Reward learning from pixel data": the whole reward model is fine-tuned
on the initial queries, then the backbone is frozen).

**Fine-tuning** (:func:`finetune`): the encoder and the head trained together on the
warm-up pairs' Bradley–Terry loss, with the run's BT temperature β, by ``finetune_steps``
minibatches of ``finetune_batch`` pairs drawn uniformly with replacement, with Adam or SGD
(momentum 0.9) at ``finetune_lr``; the paper's settings are SGD, lr 1e-4, 3,000 × 16. The
head starts from a fresh initialisation (LeCun normal, :class:`~prefekf.maths.reward_model.RewardMLP`)
and the encoder from :func:`~prefekf.learning.image_pretrain.initial_encoder`. The key is
folded from the run seed, so the result depends on the seed, the warm-up pairs and their
labels, the encoder's start and the settings: it is cached under
``<cache>/finetuned/<digest>.npz``, and an active and a random run of one seed (same
warm-up) share it.

**Embedding** (:func:`embed_rows`): each requested row's frame stack through the frozen
encoder, in batches of ``embed_chunk`` stacks (one compiled shape; the last batch padded),
each batch reading its frames once.
"""

from __future__ import annotations

import hashlib
import json
import time
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np
import optax

from ..data.datasets import cache_root
from ..data.datasets.images import ImageDataset, frame_stack_rows
from ..data.pairs import QuerySet
from ..maths.image_model import FramePairs, ImageRewardModel
from .image_pretrain import dataset_digest, load_params, optimise_in_chunks, save_params

__all__ = ["frame_pairs", "finetune", "cached_finetune", "embed_rows", "FINETUNE_KEY"]

FINETUNE_KEY = 0xF17E


def frame_pairs(ds: ImageDataset, qs: QuerySet, y: np.ndarray, max_len: int, k: int) -> tuple[np.ndarray, FramePairs]:
    """The frames ``[U, H, W, 3]`` the pairs ``qs`` touch (read once) and the pairs as
    indices into them."""
    offs = np.arange(max_len)

    def steps(start, length):
        rows = start[:, None] + np.minimum(offs[None, :], np.maximum(length[:, None] - 1, 0))
        return rows, (offs[None, :] < length[:, None]).astype(np.float32)

    (ra, ma), (rb, mb) = steps(qs.a_start, qs.a_len), steps(qs.b_start, qs.b_len)
    stacks_a = frame_stack_rows(ds, ra.reshape(-1), k).reshape(*ra.shape, k)
    stacks_b = frame_stack_rows(ds, rb.reshape(-1), k).reshape(*rb.shape, k)
    need = np.unique(np.concatenate([stacks_a.reshape(-1), stacks_b.reshape(-1)]))
    local = lambda s: np.searchsorted(need, s).astype(np.int32)  # noqa: E731
    pairs = FramePairs(local(stacks_a), ma, local(stacks_b), mb, np.asarray(y, np.float32), np.ones(qs.size, np.float32))
    return ds.frames.read(need), pairs


def finetune(key: jax.Array, model: ImageRewardModel, encoder_params: dict[str, Any], frames: np.ndarray, pairs: FramePairs,
             *, steps: int, batch: int, lr: float, optimizer: str, beta: float,
             progress: Callable[[int, int], None] | None = None) -> tuple[dict[str, Any], np.ndarray]:
    """The fine-tuned parameters ``{"encoder", "head"}`` and the loss before each step."""
    k_head, k_steps = jax.random.split(key)
    params = {"encoder": {k: jnp.asarray(v) for k, v in encoder_params.items()}, "head": jax.jit(model.head.init)(k_head)}
    opt = optax.adam(lr) if optimizer == "adam" else optax.sgd(lr, momentum=0.9)
    frames_j, pairs_j = jnp.asarray(frames), jax.tree.map(jnp.asarray, pairs)
    n = pairs.y.shape[0]

    def loss_fn(p, k):
        idx = jax.random.randint(k, (batch,), 0, n)
        return model.bt_loss(p, frames_j, jax.tree.map(lambda a: a[idx], pairs_j), beta)

    return optimise_in_chunks(k_steps, loss_fn, opt, params, steps, progress)


def cached_finetune(seed: int, model: ImageRewardModel, encoder_params: dict[str, Any], init_record: dict[str, Any],
                    ds: ImageDataset, warm: QuerySet, warm_y: np.ndarray, max_len: int, image: Any, beta: float,
                    progress: Callable[[str, int, int], None] | None = None) -> tuple[dict[str, Any], dict[str, Any]]:
    """:func:`finetune` on the warm-up pairs, through the cache (module docstring)."""
    settings = {"steps": image.finetune_steps, "batch": image.finetune_batch, "lr": image.finetune_lr,
                "optimizer": image.finetune_optimizer, "beta": beta, "seed": int(seed), "model": repr(model)}
    ident = {**settings, "data": dataset_digest(ds), "encoder_start": init_record["digest"],
             "warmup": hashlib.sha256(np.ascontiguousarray(np.stack([warm.a_start, warm.a_len, warm.b_start, warm.b_len]))
                                      .tobytes() + np.asarray(warm_y, np.float32).tobytes()).hexdigest()}
    digest = hashlib.sha256(json.dumps(ident, sort_keys=True).encode()).hexdigest()[:24]
    path = cache_root() / "finetuned" / f"{digest}.npz"
    record = {"finetune": {k: v for k, v in settings.items() if k != "model"}, "finetune_cache": str(path)}
    saved = load_params(path)
    if saved is not None and "head" in saved:
        enc = {k[len("encoder/"):]: v for k, v in saved.items() if k.startswith("encoder/")}
        return {"encoder": enc, "head": saved["head"]}, {**record, "finetune_cached": True}
    t0 = time.perf_counter()
    frames, pairs = frame_pairs(ds, warm, warm_y, max_len, model.encoder.frame_stack)
    cb = (lambda d, n: progress("fine-tuning on the warm-up", d, n)) if progress is not None else None
    key = jax.random.fold_in(jax.random.key(seed), FINETUNE_KEY)
    params, losses = finetune(key, model, encoder_params, frames, pairs, steps=image.finetune_steps, batch=image.finetune_batch,
                              lr=image.finetune_lr, optimizer=image.finetune_optimizer, beta=beta, progress=cb)
    out = {"encoder": {k: np.asarray(v) for k, v in params["encoder"].items()}, "head": np.asarray(params["head"])}
    save_params(path, {**{f"encoder/{k}": v for k, v in out["encoder"].items()}, "head": out["head"]}, ident)
    tail = losses[-min(25, losses.size):] if losses.size else losses
    return out, {**record, "finetune_cached": False, "finetune_s": time.perf_counter() - t0,
                 "finetune_loss_first": float(losses[: min(25, losses.size)].mean()) if losses.size else None,
                 "finetune_loss_last": float(tail.mean()) if tail.size else None}


def embed_rows(model: ImageRewardModel, encoder_params: dict[str, Any], ds: ImageDataset, rows: np.ndarray, chunk: int,
               progress: Callable[[int, int], None] | None = None) -> np.ndarray:
    """float32 ``[len(rows), E]``: each row's frame-stack embedding (module docstring)."""
    k, rows = model.encoder.frame_stack, np.asarray(rows, np.int64)
    params = {name: jnp.asarray(v) for name, v in encoder_params.items()}
    embed = jax.jit(model.embed)
    out = np.zeros((rows.size, model.encoder.embed_dim), np.float32)
    for i in range(0, rows.size, chunk):
        part = rows[i: i + chunk]
        stacks = frame_stack_rows(ds, np.pad(part, (0, chunk - part.size), mode="edge"), k)
        need = np.unique(stacks)
        frames = ds.frames.read(need)
        # the frames array has one shape per batch: padded to chunk · k frames
        frames = np.concatenate([frames, np.zeros((chunk * k - need.size, *frames.shape[1:]), np.uint8)])
        e = embed(params, jnp.asarray(frames), jnp.asarray(np.searchsorted(need, stacks).astype(np.int32)))
        out[i: i + part.size] = np.asarray(e)[: part.size]
        if progress is not None:
            progress(min(i + chunk, rows.size), rows.size)
    return out
