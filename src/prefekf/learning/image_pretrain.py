"""Where the encoder starts: a weights file, self-supervised pretraining on the dataset's
own frames, or a random initialisation (:func:`initial_encoder`).

**Self-supervised pretraining** (``image.pretrain_steps`` > 0, no weights file): temporal
contrastive learning on frames alone (augmented temporal contrast, Stooke et al. 2021;
InfoNCE, van den Oord et al. 2018) — no reward, action, label or simulator state is read.
Each step draws ``pretrain_batch`` anchor steps t and positives t + Δ (Δ uniform in 1…3,
same trajectory), shifts each frame stack by up to ±4 pixels (DrQ's random shift: edge
padding, random crop), embeds both, projects them (a linear layer to 128, discarded after)
and minimises the symmetric InfoNCE loss with cosine similarities at temperature 0.1: each
anchor must pick out its own positive among the batch's. Adam, ``pretrain_lr``. Frames:
every step when the dataset has at most 20,000, else 20,000 from windows of 64 steps drawn
at random. The key is fixed (``jax.random.key(0)``), so the result depends on the dataset
and the encoder's settings only, and is cached as ``<cache>/encoders/<digest>.npz``.
"""

from __future__ import annotations

import hashlib
import json
import logging
import time
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np
import optax

from ..data.datasets import cache_root
from ..data.datasets.images import ImageDataset, frame_stack_rows, trajectory_of_rows
from ..maths.image_model import stack_frames
from .encoder_weights import load_encoder_weights

__all__ = ["initial_encoder", "pretrain_encoder", "optimise_in_chunks", "random_shift", "info_nce", "dataset_digest", "params_digest",
           "save_params", "load_params", "MAX_PRETRAIN_FRAMES"]

log = logging.getLogger(__name__)
MAX_PRETRAIN_FRAMES = 20_000
_WINDOW, _MAX_DELTA, _SHIFT, _TAU, _PROJ = 64, 3, 4, 0.1, 128
_CHUNK = 25


def dataset_digest(ds: ImageDataset) -> str:
    """SHA-256 of what the frames-based computations depend on: rewards, trajectory
    bounds and the frames' digest."""
    h = hashlib.sha256(ds.frames_digest.encode())
    for a in (ds.starts, ds.lengths, ds.rewards):
        if a is not None:
            h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


def params_digest(params: dict[str, Any]) -> str:
    h = hashlib.sha256()
    for k in sorted(params):
        a = np.ascontiguousarray(np.asarray(params[k]))
        h.update(f"{k}{a.dtype.str}{a.shape}".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def save_params(path: Any, params: dict[str, Any], meta: dict[str, Any]) -> None:
    from ..data.datasets.cache import check_cache_file

    check_cache_file(path)
    tmp = path.with_name(f".{path.name}.tmp.npz")
    np.savez(tmp, **{k: np.asarray(v) for k, v in params.items()}, meta_json=np.frombuffer(json.dumps(meta).encode(), np.uint8))
    tmp.replace(path)


def load_params(path: Any) -> dict[str, np.ndarray] | None:
    """A cached parameter file, or None if absent or unreadable (it is recomputed)."""
    if not path.is_file():
        return None
    try:
        with np.load(path) as f:
            return {k: np.asarray(f[k]) for k in f.files if k != "meta_json"}
    except (OSError, ValueError) as exc:
        log.warning("cached parameters %s unreadable (%s); recomputing", path, exc)
        return None


def random_shift(key: jax.Array, stacks: jax.Array, pad: int = _SHIFT) -> jax.Array:
    """Each stack ``[n, H, W, C]`` shifted by up to ±``pad`` pixels (edge padding, crop)."""
    n, h, w, _ = stacks.shape
    padded = jnp.pad(stacks, ((0, 0), (pad, pad), (pad, pad), (0, 0)), mode="edge")
    offs = jax.random.randint(key, (n, 2), 0, 2 * pad + 1)
    return jax.vmap(lambda x, o: jax.lax.dynamic_slice(x, (o[0], o[1], 0), (h, w, x.shape[-1])))(padded, offs)


def info_nce(za: jax.Array, zb: jax.Array, tau: float = _TAU) -> jax.Array:
    """Symmetric InfoNCE over a batch: row i of ``za`` and of ``zb`` are the positive pair."""
    za = za / jnp.linalg.norm(za, axis=-1, keepdims=True)
    zb = zb / jnp.linalg.norm(zb, axis=-1, keepdims=True)
    logits = za @ zb.T / tau
    labels = jnp.arange(za.shape[0])
    ce = lambda lg: -jnp.mean(jax.nn.log_softmax(lg, axis=-1)[labels, labels])  # noqa: E731
    return 0.5 * (ce(logits) + ce(logits.T))


def _pretrain_rows(ds: ImageDataset) -> np.ndarray:
    """The rows pretraining reads (module docstring)."""
    T = ds.num_states
    if T <= MAX_PRETRAIN_FRAMES:
        return np.arange(T, dtype=np.int64)
    rng = np.random.default_rng(0x55E1)
    starts = np.sort(rng.choice(T, MAX_PRETRAIN_FRAMES // _WINDOW, replace=False))
    rows = np.unique(np.concatenate([np.arange(s, min(s + _WINDOW, T)) for s in starts]))
    return rows


def _pairs_table(ds: ImageDataset, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Anchors (indices into ``rows``) with at least one positive, and their largest Δ."""
    traj = trajectory_of_rows(ds, rows)
    pos = {int(r): i for i, r in enumerate(rows)}
    max_delta = np.zeros(rows.size, np.int64)
    for d in range(1, _MAX_DELTA + 1):
        ok = np.array([pos.get(int(r) + d) is not None for r in rows]) & (trajectory_of_rows(ds, rows + d) == traj)
        max_delta = np.where((max_delta == d - 1) & ok, d, max_delta)
    anchors = np.flatnonzero(max_delta > 0)
    return anchors, max_delta[anchors]


def pretrain_encoder(encoder: Any, ds: ImageDataset, *, steps: int, batch: int, lr: float,
                     progress: Callable[[int, int], None] | None = None) -> dict[str, np.ndarray]:
    """Self-supervised parameters of ``encoder`` on ``ds``'s frames (module docstring)."""
    rows = _pretrain_rows(ds)
    anchors, max_delta = _pairs_table(ds, rows)
    if anchors.size < 2:
        raise ValueError(f"{ds.source or ds.name}: too few consecutive frames to pretrain the encoder on; use --pretrain-steps 0")
    k = encoder.frame_stack
    need = np.unique(frame_stack_rows(ds, rows, k))
    frames = jnp.asarray(ds.frames.read(need))
    stack_idx = jnp.asarray(np.searchsorted(need, frame_stack_rows(ds, rows, k)).astype(np.int32))  # [len(rows), k]
    anchors_j, max_delta_j = jnp.asarray(anchors.astype(np.int32)), jnp.asarray(max_delta.astype(np.int32))
    key = jax.random.key(0)
    k_enc, k_proj, k_steps = jax.random.split(key, 3)
    params = {"encoder": jax.jit(encoder.init)(k_enc),
              "proj": jax.random.normal(k_proj, (encoder.embed_dim, _PROJ)) / jnp.sqrt(encoder.embed_dim)}
    opt = optax.adam(lr)

    def loss_fn(p, key):
        k_pick, k_delta, k_a, k_b = jax.random.split(key, 4)
        i = jax.random.randint(k_pick, (batch,), 0, anchors_j.shape[0])
        a = anchors_j[i]
        b = a + jax.random.randint(k_delta, (batch,), 1, max_delta_j[i] + 1)
        za = encoder.apply(p["encoder"], random_shift(k_a, stack_frames(frames, stack_idx[a])))
        zb = encoder.apply(p["encoder"], random_shift(k_b, stack_frames(frames, stack_idx[b])))
        return info_nce(za @ p["proj"], zb @ p["proj"])

    params, losses = optimise_in_chunks(k_steps, loss_fn, opt, params, steps, progress)
    log.info("encoder pretraining: final InfoNCE loss %.3f", float(losses[-1]) if steps else float("nan"))
    return {k: np.asarray(v) for k, v in params["encoder"].items()}


def optimise_in_chunks(key: jax.Array, loss_fn: Callable[[Any, jax.Array], jax.Array], opt: optax.GradientTransformation,
                       params: Any, steps: int, progress: Callable[[int, int], None] | None = None) -> tuple[Any, np.ndarray]:
    """``steps`` optimiser steps on ``loss_fn(params, key_t)`` (one key per step, split from
    ``key``), scanned in jitted chunks of 25 so ``progress(done, steps)`` hears between
    them; the parameters after the last step and the loss before each step [steps]."""

    @jax.jit
    def chunk(p, s, keys):
        def step(carry, k):
            p, s = carry
            loss, g = jax.value_and_grad(loss_fn)(p, k)
            u, s = opt.update(g, s, p)
            return (optax.apply_updates(p, u), s), loss

        (p, s), losses = jax.lax.scan(step, (p, s), keys)
        return p, s, losses

    state, keys, losses = opt.init(params), jax.random.split(key, max(steps, 1)), []
    for start in range(0, steps, _CHUNK):
        params, state, part = chunk(params, state, keys[start: start + _CHUNK])
        losses.append(np.asarray(part))
        if progress is not None:
            progress(min(start + _CHUNK, steps), steps)
    return params, np.concatenate(losses) if losses else np.zeros(0, np.float32)


def initial_encoder(image: Any, encoder: Any, ds: ImageDataset,
                    progress: Callable[[str, int, int], None] | None = None) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """The encoder's starting parameters and a record of where they came from: the weights
    file, the (cached) self-supervised pretraining, or a random initialisation."""
    template = jax.eval_shape(encoder.init, jax.random.key(0))  # names and shapes only
    if image.encoder_weights:
        params = load_encoder_weights(image.encoder_weights, encoder, template)
        return params, {"encoder_init": "weights", "weights_file": str(image.encoder_weights), "digest": params_digest(params)}
    if image.pretrain_steps == 0:
        params = {k: np.asarray(v) for k, v in jax.jit(encoder.init)(jax.random.key(0)).items()}
        return params, {"encoder_init": "random", "digest": params_digest(params)}
    settings = {"encoder": repr(encoder), "steps": image.pretrain_steps, "batch": image.pretrain_batch, "lr": image.pretrain_lr,
                "objective": "temporal-infonce-v1"}
    digest = hashlib.sha256(json.dumps({"data": dataset_digest(ds), **settings}, sort_keys=True).encode()).hexdigest()[:24]
    path = cache_root() / "encoders" / f"{digest}.npz"
    params = load_params(path)
    record = {"encoder_init": "self-supervised", "cache": str(path), **settings}
    if params is not None and set(params) == set(template):
        return params, {**record, "cached": True, "digest": params_digest(params)}
    t0 = time.perf_counter()
    cb = (lambda d, n: progress("pretraining the encoder", d, n)) if progress is not None else None
    params = pretrain_encoder(encoder, ds, steps=image.pretrain_steps, batch=image.pretrain_batch, lr=image.pretrain_lr, progress=cb)
    save_params(path, params, {**settings, "dataset": ds.source or ds.name})
    return params, {**record, "cached": False, "pretrain_s": time.perf_counter() - t0, "digest": params_digest(params)}
