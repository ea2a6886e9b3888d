"""DeepEnsemble: M independently initialised reward MLPs, each retrained on all data.

Paper (SPEC §3, appendix "Implementation details"/"Baselines"): M = 5 networks with
different weight initialisations and different minibatch streams; Adam, lr 1e-4 (optax
defaults), batch 8; 420 steps on the warm-up pairs; after every new label each member is
trained by gradient descent on *all* data seen so far.

Choices the paper leaves open, documented here:

- Steps per update: the paper states the 420 warm-up steps but not the per-update count;
  ``update_steps`` defaults to the warm-up count (420). It is the knob for the "same
  compute" experiment (:func:`~prefekf.posteriors.training.reduced_compute`).
- Retraining continues from each member's current parameters *and* Adam state (warm
  start), not from a fresh initialisation: the members keep their diversity from their
  own initialisation and minibatch history, and each update costs a fixed number of steps.
- Members' keys: one init key and one training key per member per call, all split from
  the caller's key, so members never share a minibatch stream (minibatches are drawn with
  replacement, so this holds when the data are fewer than a batch).

``sample`` returns the M members themselves (no randomness); asking for n ≠ M raises.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from jax import Array

from ..models import LabelledPairs, RewardMLP, bt_loss
from .base import PosteriorMethod
from .training import PairBuffer, append_pair, make_buffer, make_optimizer, train_steps

__all__ = ["EnsembleConfig", "EnsembleState", "EnsembleInfo", "make_ensemble"]


@dataclass(frozen=True)
class EnsembleConfig:
    """DeepEnsemble hyperparameters, paper defaults.

    ``parallel=True`` trains the members together with ``vmap``; ``False`` trains them one
    after another (``lax.map``), which needs one member's memory instead of M (the paper's
    scaling runs).
    """

    num_members: int = 5
    learning_rate: float = 1e-4
    batch_size: int = 8
    warmup_steps: int = 420
    update_steps: int = 420
    parallel: bool = True

    @property
    def num_samples(self) -> int:
        return self.num_members


class EnsembleState(NamedTuple):
    params: Array      # [M, P]  member parameters
    opt_state: Any     # Adam state, every leaf with a leading member axis M
    buffer: PairBuffer  # all labelled pairs so far, capacity rows


class EnsembleInfo(NamedTuple):
    loss: Array      # mean over members of the BT NLL on all data after training
    loss_max: Array  # worst member's BT NLL on all data after training


def _train_members(
    keys: Array,
    params: Array,
    opt_state: Any,
    pairs: LabelledPairs,
    *,
    num_steps: int,
    batch_size: int,
    loss_fn,
    optimizer,
    parallel: bool,
) -> tuple[Array, Any]:
    """Train each member m on ``pairs`` with its own key ``keys[m]``.

    keys ``[M, 2]``, params ``[M, P]``, opt_state leaves ``[M, ...]``; the buffer is shared.
    ``parallel``: vmap over members, else lax.map (sequential, one member in memory).
    """

    def one(args):
        k, p, s = args
        p, s, _ = train_steps(k, p, s, pairs, num_steps=num_steps, batch_size=batch_size, loss_fn=loss_fn, optimizer=optimizer)
        return p, s

    if parallel:
        return jax.vmap(lambda k, p, s: one((k, p, s)))(keys, params, opt_state)
    return jax.lax.map(one, (keys, params, opt_state))


def make_ensemble(model: RewardMLP, config: EnsembleConfig = EnsembleConfig(), *, beta: float = 1.0) -> PosteriorMethod:
    """DeepEnsemble behind the posterior-method protocol (see module docstring)."""
    if config.num_members < 1:
        raise ValueError(f"num_members must be >= 1, got {config.num_members}")
    if config.batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {config.batch_size}")
    optimizer = make_optimizer("adam", config.learning_rate)
    m = config.num_members

    def loss_fn(theta, batch, key):
        del key
        return bt_loss(model, theta, batch, beta)

    def full_losses(params, pairs):
        return jax.vmap(lambda t: bt_loss(model, t, pairs, beta))(params)

    def train(key, params, opt_state, pairs, num_steps):
        return _train_members(
            jax.random.split(key, m),
            params,
            opt_state,
            pairs,
            num_steps=num_steps,
            batch_size=config.batch_size,
            loss_fn=loss_fn,
            optimizer=optimizer,
            parallel=config.parallel,
        )

    def init(key: Array, warmup: LabelledPairs, capacity: int = 0) -> EnsembleState:
        buffer = make_buffer(warmup, max(capacity, int(warmup.y.shape[0])))
        k_init, k_train = jax.random.split(key)
        params = jax.vmap(model.init)(jax.random.split(k_init, m))
        opt_state = jax.vmap(optimizer.init)(params)
        steps = config.warmup_steps if warmup.y.shape[0] > 0 else 0
        params, opt_state = train(k_train, params, opt_state, buffer.pairs, steps)
        return EnsembleState(params=params, opt_state=opt_state, buffer=buffer)

    def update(key: Array, state: EnsembleState, pair: LabelledPairs) -> tuple[EnsembleState, EnsembleInfo]:
        buffer = append_pair(state.buffer, pair)
        params, opt_state = train(key, state.params, state.opt_state, buffer.pairs, config.update_steps)
        losses = full_losses(params, buffer.pairs)
        info = EnsembleInfo(loss=jnp.mean(losses), loss_max=jnp.max(losses))
        return EnsembleState(params=params, opt_state=opt_state, buffer=buffer), info

    def sample(key: Array, state: EnsembleState, n: int) -> Array:
        del key  # the ensemble's "samples" are its members
        if n != m:
            raise ValueError(f"an ensemble of {m} members can only return n = {m} samples, got n = {n}")
        return state.params

    return PosteriorMethod(name="ensemble", init=init, update=update, sample=sample, num_samples=m)
