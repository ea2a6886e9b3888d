"""The image reward model: frame stacks → encoder → embedding → MLP head → reward (paper
appendix "Reward learning from pixel data": a ResNet18 backbone and a two-layer MLP head of
256 units).

Per time step t the encoder sees the stack of frames t − k + 1 … t (``k`` = 3 by default;
one frame does not show velocity, which locomotion rewards pay for), the head
(:class:`~prefekf.maths.reward_model.RewardMLP` on the embedding) gives r(frame_t), and
with ``pooling="sum"`` (the default) a segment's return is Σ_t m_t r(frame_t): per-frame
rewards, which the pool scoring's prefix sums, EPIC and relabelling need. The paper
mean-pools the embeddings over the segment and applies the head once (``pooling="mean"``):
R(τ) = head(Σ_t m_t e_t / Σ_t m_t). Either way p(τ_a ≻ τ_b) = σ(β (R(τ_a) − R(τ_b))).

Parameters: ``{"encoder": {name: array}, "head": θ [P]}`` (the head's flat vector, the one
every posterior method works on once the backbone is frozen). Frames arrive as one
``uint8 [U, H, W, 3]`` array of the frames a batch touches and int index arrays into it,
so a frame shared by overlapping stacks is stored once.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from jax import Array

from .reward_model import RewardMLP, bt_log_likelihood

__all__ = ["POOLINGS", "ImageRewardModel", "FramePairs", "stack_frames"]

POOLINGS = ("sum", "mean")


class FramePairs(NamedTuple):
    """Labelled segment pairs as indices into a frame array: ``ia``/``ib`` int32
    ``[n, L, k]`` (each step's stack), ``ma``/``mb`` ``[n, L]`` step masks, ``y`` ``[n]``
    labels, ``w`` ``[n]`` row weights."""

    ia: Array
    ma: Array
    ib: Array
    mb: Array
    y: Array
    w: Array


def stack_frames(frames: Array, idx: Array) -> Array:
    """``frames [U, H, W, 3]``, ``idx [n, k]`` → stacks ``[n, H, W, 3k]`` (oldest frame first)."""
    x = frames[idx]  # [n, k, H, W, 3]
    n, k, h, w, c = x.shape
    return jnp.transpose(x, (0, 2, 3, 1, 4)).reshape(n, h, w, k * c)


@dataclass(frozen=True)
class ImageRewardModel:
    """Encoder + head + pooling (module docstring)."""

    encoder: Any
    head: RewardMLP
    pooling: str = "sum"

    def __post_init__(self) -> None:
        if self.pooling not in POOLINGS:
            raise ValueError(f"pooling must be one of {POOLINGS}, got {self.pooling!r}")
        if self.head.obs_dim != self.encoder.embed_dim:
            raise ValueError(f"head takes {self.head.obs_dim} inputs, the encoder gives {self.encoder.embed_dim}")

    def init(self, key: Array) -> dict[str, Any]:
        k_enc, k_head = jax.random.split(key)
        return {"encoder": self.encoder.init(k_enc), "head": self.head.init(k_head)}

    def embed(self, enc_params: Any, frames: Array, idx: Array) -> Array:
        """Embeddings ``[n, E]`` of the stacks ``idx [n, k]`` of ``frames``."""
        return self.encoder.apply(enc_params, stack_frames(frames, idx))

    def segment_returns(self, params: Any, frames: Array, idx: Array, mask: Array) -> Array:
        """R(τ) of segments ``idx [B, L, k]`` with masks ``[B, L]`` → ``[B]``."""
        b, L, k = idx.shape
        e = self.embed(params["encoder"], frames, idx.reshape(b * L, k)).reshape(b, L, -1)
        if self.pooling == "mean":
            pooled = jnp.sum(e * mask[..., None], axis=1) / jnp.maximum(jnp.sum(mask, axis=1), 1.0)[:, None]
            return self.head.reward(params["head"], pooled)
        return jnp.sum(self.head.reward(params["head"], e) * mask, axis=-1)

    def pair_logits(self, params: Any, frames: Array, pairs: FramePairs, beta: float) -> Array:
        ra = self.segment_returns(params, frames, pairs.ia, pairs.ma)
        rb = self.segment_returns(params, frames, pairs.ib, pairs.mb)
        return beta * (ra - rb)

    def bt_loss(self, params: Any, frames: Array, pairs: FramePairs, beta: float) -> Array:
        """Weighted mean negative Bradley–Terry log-likelihood."""
        ll = bt_log_likelihood(self.pair_logits(params, frames, pairs, beta), pairs.y)
        return -jnp.sum(ll * pairs.w) / jnp.maximum(jnp.sum(pairs.w), 1.0)
