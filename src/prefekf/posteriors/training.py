"""Shared pieces of the retrain-on-all-data baselines (ensemble, dropout, Laplace, LLMCMC).

- A fixed-capacity padded buffer of :class:`~prefekf.models.LabelledPairs` (``capacity``
  rows, ``w = 0`` on empty rows, a row count) so ``update`` has the same shapes at every
  step and the loop compiles it once (SPEC §8 "Compile once").
- Minibatch gradient training with optax in one ``lax.scan``. Each step draws its
  minibatch *with replacement* uniformly among the valid rows (``w > 0``) from its own
  key, so training works when the data are fewer than a batch (warm-up: 8 pairs, batch 8)
  and two runs with different keys see different minibatch streams (SPEC §8
  "Independent ensemble members").

Nothing here is jitted; callers jit the method's ``init`` / ``update`` once per run.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import optax
from jax import Array

from ..models import LabelledPairs

__all__ = [
    "PairBuffer",
    "make_buffer",
    "append_pair",
    "sample_minibatch",
    "make_optimizer",
    "train_steps",
    "reduced_compute",
]

#: loss_fn(params, minibatch, key) -> scalar; ``key`` is for stochastic losses (dropout).
LossFn = Callable[[Any, LabelledPairs, Array], Array]


class PairBuffer(NamedTuple):
    """All labelled pairs seen so far, padded to a fixed capacity.

    pairs: batched LabelledPairs with ``capacity`` rows; rows ``[count, capacity)`` are
        zeros with ``w = 0``.
    count: int32 scalar, number of filled rows.
    """

    pairs: LabelledPairs
    count: Array


def make_buffer(warmup: LabelledPairs, capacity: int) -> PairBuffer:
    """Buffer of ``capacity`` rows holding the ``n`` (static, ``>= 0``) warm-up rows first.

    Raises ValueError (at trace time) if ``n > capacity``.
    """
    n = int(warmup.y.shape[0])
    if warmup.y.ndim != 1:
        raise ValueError(f"warm-up pairs must be batched (y of shape [n]), got y.shape={warmup.y.shape}")
    if capacity < n:
        raise ValueError(f"capacity ({capacity}) is smaller than the number of warm-up pairs ({n})")

    def pad(a: Array) -> Array:
        a = jnp.asarray(a)
        out = jnp.zeros((capacity, *a.shape[1:]), dtype=a.dtype)
        return out.at[:n].set(a) if n else out

    return PairBuffer(pairs=jax.tree.map(pad, warmup), count=jnp.asarray(n, jnp.int32))


def append_pair(buffer: PairBuffer, pair: LabelledPairs) -> PairBuffer:
    """Write one unbatched pair into row ``count`` and increment the count.

    Past capacity the write is dropped (JAX scatter semantics) and the count saturates:
    size the buffer as warm-up + budget.
    """
    capacity = buffer.pairs.y.shape[0]
    pairs = jax.tree.map(lambda b, x: b.at[buffer.count].set(jnp.asarray(x, b.dtype), mode="drop"), buffer.pairs, pair)
    return PairBuffer(pairs=pairs, count=jnp.minimum(buffer.count + 1, capacity))


def sample_minibatch(key: Array, pairs: LabelledPairs, batch_size: int) -> LabelledPairs:
    """``batch_size`` rows drawn uniformly *with replacement* among rows with ``w > 0``.

    With no valid row the draw is uniform over all rows; those rows have ``w = 0``, so a
    w-weighted loss (``bt_loss``) is zero and gives no gradient.
    """
    valid = pairs.w > 0
    logits = jnp.where(jnp.any(valid), jnp.where(valid, 0.0, -jnp.inf), 0.0)
    idx = jax.random.categorical(key, logits, shape=(batch_size,))
    return jax.tree.map(lambda a: a[idx], pairs)


def make_optimizer(name: str, learning_rate: float, momentum: float = 0.9) -> optax.GradientTransformation:
    """``"adam"`` (optax defaults: b1 0.9, b2 0.999, eps 1e-8) or ``"sgd"`` (with ``momentum``;
    0 gives plain SGD)."""
    if name == "adam":
        return optax.adam(learning_rate)
    if name == "sgd":
        return optax.sgd(learning_rate, momentum=momentum or None)
    raise ValueError(f"optimizer must be 'adam' or 'sgd', got {name!r}")


def train_steps(
    key: Array,
    params: Any,
    opt_state: Any,
    pairs: LabelledPairs,
    *,
    num_steps: int,
    batch_size: int,
    loss_fn: LossFn,
    optimizer: optax.GradientTransformation,
) -> tuple[Any, Any, Array]:
    """``num_steps`` (static) optimiser steps on minibatches of ``pairs``.

    Step t uses key_t = split(key, num_steps)[t], split once more into a minibatch key
    and a loss key (e.g. a dropout mask). Returns (params, opt_state, losses ``[num_steps]``),
    the minibatch loss before each step. ``num_steps = 0`` returns the inputs unchanged.
    """
    if num_steps == 0:
        return params, opt_state, jnp.zeros((0,), jnp.float32)

    def step(carry, k):
        p, s = carry
        k_batch, k_loss = jax.random.split(k)
        batch = sample_minibatch(k_batch, pairs, batch_size)
        loss, grads = jax.value_and_grad(loss_fn)(p, batch, k_loss)
        updates, s = optimizer.update(grads, s, p)
        return (optax.apply_updates(p, updates), s), loss

    (params, opt_state), losses = jax.lax.scan(step, (params, opt_state), jax.random.split(key, num_steps))
    return params, opt_state, losses


def reduced_compute(config: Any, update_steps: int) -> Any:
    """The same config with ``update_steps`` gradient steps per label (SPEC §6.4 "same
    compute budget": cut the baselines' per-update SGD steps to the EKF's cost). For
    LLMCMC this cuts the network retraining only; the NUTS counts stay as configured."""
    if update_steps < 0:
        raise ValueError(f"update_steps must be >= 0, got {update_steps}")
    return dataclasses.replace(config, update_steps=update_steps)
