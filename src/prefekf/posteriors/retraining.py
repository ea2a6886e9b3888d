"""The retrain-on-all-data combinator shared by the four baselines (paper appendix "Baseline algorithms").

Every baseline keeps all labelled pairs, trains a network by minibatch gradient descent
on them (420 steps on the warm-up pairs; ``update_steps`` more after each label,
continuing from the current weights and optimiser state), then fits its posterior on
top of the trained network. :func:`make_retraining_method` owns everything they share:

- a fixed-capacity padded buffer of :class:`~prefekf.maths.reward_model.LabelledPairs` (``capacity``
  rows, ``w = 0`` on empty rows, a row count), so ``update`` has the same shapes at every
  step and the loop compiles it once;
- the warm-up rule (no training without warm-up data) and the key schedule;
- minibatch training with optax in one ``lax.scan``. Each step draws its minibatch *with
  replacement* uniformly among the valid rows (``w > 0``) from its own key, so training
  works when the data are fewer than a batch (warm-up: 8 pairs, batch 8) and members with
  different keys see different minibatch streams (independent ensemble members).

Each baseline supplies a :class:`Retraining`: how to initialise its parameters, its
:class:`Trainer` (loss + optimiser, optionally over ensemble members), its posterior fit
and its sampler. Nothing here is jitted; the loop jits ``init`` / ``update`` once per run.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import optax
from jax import Array

from ..common.fields import check, setting
from ..maths.reward_model import LabelledPairs
from .base import PosteriorMethod

__all__ = [
    "PairBuffer", "make_buffer", "append_pair", "sample_minibatch", "make_optimizer", "train_steps",
    "Trainer", "make_trainer", "Retraining", "RetrainState", "make_retraining_method", "reduced_compute", "TrainingConfig",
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
    key: Array, params: Any, opt_state: Any, pairs: LabelledPairs, *, num_steps: int, batch_size: int, loss_fn: LossFn,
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


class Trainer(NamedTuple):
    """``init(params) -> opt_state`` and ``train(key, params, opt_state, pairs, num_steps)
    -> (params, opt_state)``."""

    init: Callable[[Any], Any]
    train: Callable[..., tuple[Any, Any]]


def make_trainer(
    make_loss: Callable[[LabelledPairs], LossFn], optimizer: optax.GradientTransformation, batch_size: int, *,
    members: int | None = None, parallel: bool = True,
) -> Trainer:
    """Minibatch training of one network, or of ``members`` networks with leading axis M.

    ``make_loss(pairs)`` gives the minibatch loss for the current data (a MAP prior may
    scale with the number of pairs). Members get keys ``split(key, M)`` (independent
    minibatch streams) and are trained together with ``vmap`` (``parallel``) or one after
    another with ``lax.map`` (one member's memory).
    """
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")

    def one(key, params, opt_state, pairs, num_steps):
        params, opt_state, _ = train_steps(key, params, opt_state, pairs, num_steps=num_steps, batch_size=batch_size,
                                           loss_fn=make_loss(pairs), optimizer=optimizer)
        return params, opt_state

    if members is None:
        return Trainer(init=optimizer.init, train=one)

    def train_members(key, params, opt_state, pairs, num_steps):
        keys = jax.random.split(key, members)
        if parallel:
            return jax.vmap(lambda k, p, s: one(k, p, s, pairs, num_steps))(keys, params, opt_state)
        return jax.lax.map(lambda a: one(a[0], a[1], a[2], pairs, num_steps), (keys, params, opt_state))

    return Trainer(init=jax.vmap(optimizer.init), train=train_members)


class Retraining(NamedTuple):
    """What one baseline supplies to :func:`make_retraining_method`.

    init_params(key) -> params          fresh network(s)
    trainer                              its loss and optimiser (:func:`make_trainer`)
    fit(key, params, buffer, previous) -> (posterior, info)
                                         the posterior on top of the trained network;
                                         ``previous`` is the last posterior (None at init),
                                         ``key`` None unless ``fit_needs_key``
    sample(key, params, posterior, n) -> thetas [n, P]
    """

    init_params: Callable[[Array], Any]
    trainer: Trainer
    fit: Callable[..., tuple[Any, Any]]
    sample: Callable[..., Array]
    fit_needs_key: bool = False


class RetrainState(NamedTuple):
    params: Any         # the trained network(s): [P], or [M, P] for an ensemble
    opt_state: Any      # optimiser state (training continues from it)
    posterior: Any      # the method's fitted posterior (() when the network is the posterior)
    buffer: PairBuffer  # all labelled pairs so far


def make_retraining_method(name: str, spec: Retraining, *, warmup_steps: int, update_steps: int, num_samples: int) -> PosteriorMethod:
    """A baseline behind the posterior-method protocol (see the module docstring).

    Keys: ``init`` splits its key into (init, train[, fit]); ``update`` trains with its key
    (or, with ``fit_needs_key``, splits it into (train, fit)).
    """

    def init(key: Array, warmup: LabelledPairs, capacity: int = 0) -> RetrainState:
        n = int(warmup.y.shape[0])
        buffer = make_buffer(warmup, max(capacity, n))
        keys = jax.random.split(key, 3 if spec.fit_needs_key else 2)
        params = spec.init_params(keys[0])
        params, opt_state = spec.trainer.train(keys[1], params, spec.trainer.init(params), buffer.pairs, warmup_steps if n > 0 else 0)
        posterior, _ = spec.fit(keys[2] if spec.fit_needs_key else None, params, buffer, None)
        return RetrainState(params=params, opt_state=opt_state, posterior=posterior, buffer=buffer)

    def update(key: Array, state: RetrainState, pair: LabelledPairs) -> tuple[RetrainState, Any]:
        buffer = append_pair(state.buffer, pair)
        k_train, k_fit = jax.random.split(key) if spec.fit_needs_key else (key, None)
        params, opt_state = spec.trainer.train(k_train, state.params, state.opt_state, buffer.pairs, update_steps)
        posterior, info = spec.fit(k_fit, params, buffer, state.posterior)
        return RetrainState(params=params, opt_state=opt_state, posterior=posterior, buffer=buffer), info

    def sample(key: Array, state: RetrainState, n: int) -> Array:
        return spec.sample(key, state.params, state.posterior, n)

    return PosteriorMethod(name=name, init=init, update=update, sample=sample, num_samples=num_samples)


def reduced_compute(config: Any, update_steps: int) -> Any:
    """The same config with ``update_steps`` gradient steps per label (the paper's "same
    compute budget" experiment: cut the baselines' per-update steps to the EKF's cost). For
    LLMCMC this cuts the network retraining only; the NUTS counts stay as configured."""
    if update_steps < 0:
        raise ValueError(f"update_steps must be >= 0, got {update_steps}")
    return dataclasses.replace(config, update_steps=update_steps)


@dataclasses.dataclass(frozen=True)
class TrainingConfig:
    """Gradient training shared by the baselines (paper appendix "Baseline algorithms" defaults: Adam, lr 1e-4,
    batch 8, 420 steps on the warm-up pairs; ``update_steps`` per new label — the paper
    gives no per-update count, so it defaults to the warm-up count)."""

    learning_rate: float = setting(1e-4, gt=0.0, help="Adam learning rate.")
    batch_size: int = setting(8, ge=1, help="Minibatch size (drawn with replacement).")
    warmup_steps: int = setting(420, ge=0, help="Gradient steps on the warm-up pairs.")
    update_steps: int = setting(420, ge=0, help="Gradient steps after each new label.")

    def __post_init__(self) -> None:
        check(self, "method.options")
