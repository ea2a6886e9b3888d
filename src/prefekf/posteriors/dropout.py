"""MC (weight) dropout: one reward MLP trained with DropConnect, sampled with random masks.

Paper (SPEC §3, appendix "Baselines"): weight-dropout probability p = 0.3 during both
training and inference; M = 100 masks for prediction; Adam lr 1e-4 (optax defaults),
batch 8, 420 steps on the warm-up pairs; after every label, gradient descent on all data.

Masking (DropConnect on weight entries, Wan et al. 2013; biases are never dropped):

    θ̃ = θ ⊙ s,   s_j = b_j / (1 − p)  with b_j ~ Bernoulli(1 − p)  at weight entries j,
                  s_j = 1                                          at bias entries,

the inverted scaling keeping E[θ̃] = θ. Training draws a fresh mask for every minibatch
step (one mask per step, shared by the minibatch) from that step's key; ``sample`` returns
n masked vectors θ̃_m = θ ⊙ s_m (MC dropout at inference).

Choices the paper leaves open: ``update_steps`` defaults to the warm-up count (420) since
the paper gives no per-update count; retraining continues from the current parameters and
Adam state (warm start).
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

__all__ = ["DropoutConfig", "DropoutState", "DropoutInfo", "make_dropout"]


@dataclass(frozen=True)
class DropoutConfig:
    """MC-dropout hyperparameters, paper defaults."""

    num_samples: int = 100
    dropout_rate: float = 0.3
    learning_rate: float = 1e-4
    batch_size: int = 8
    warmup_steps: int = 420
    update_steps: int = 420


class DropoutState(NamedTuple):
    params: Array       # [P]  the (unmasked) network θ
    opt_state: Any      # Adam state
    buffer: PairBuffer  # all labelled pairs so far


class DropoutInfo(NamedTuple):
    loss: Array  # BT NLL of the unmasked network θ on all data after training


def _dropout_params(key: Array, theta: Array, weight_mask: Array, rate: float) -> Array:
    """θ ⊙ s with s = Bernoulli(1 − p)/(1 − p) on weight entries, 1 on biases. ``[P] → [P]``."""
    if rate == 0.0:
        return theta
    keep = jax.random.bernoulli(key, 1.0 - rate, theta.shape)
    scale = jnp.where(weight_mask, keep.astype(theta.dtype) / (1.0 - rate), 1.0)
    return theta * scale


def make_dropout(model: RewardMLP, config: DropoutConfig = DropoutConfig(), *, beta: float = 1.0) -> PosteriorMethod:
    """MC dropout behind the posterior-method protocol (see module docstring)."""
    if not 0.0 <= config.dropout_rate < 1.0:
        raise ValueError(f"dropout_rate must be in [0, 1), got {config.dropout_rate}")
    if config.batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {config.batch_size}")
    optimizer = make_optimizer("adam", config.learning_rate)
    weight_mask = jnp.asarray(model.weight_mask())
    rate = float(config.dropout_rate)

    def loss_fn(theta, batch, key):
        return bt_loss(model, _dropout_params(key, theta, weight_mask, rate), batch, beta)

    def train(key, theta, opt_state, pairs, num_steps):
        theta, opt_state, _ = train_steps(
            key, theta, opt_state, pairs, num_steps=num_steps, batch_size=config.batch_size, loss_fn=loss_fn, optimizer=optimizer
        )
        return theta, opt_state

    def init(key: Array, warmup: LabelledPairs, capacity: int = 0) -> DropoutState:
        buffer = make_buffer(warmup, max(capacity, int(warmup.y.shape[0])))
        k_init, k_train = jax.random.split(key)
        theta = model.init(k_init)
        opt_state = optimizer.init(theta)
        steps = config.warmup_steps if warmup.y.shape[0] > 0 else 0
        theta, opt_state = train(k_train, theta, opt_state, buffer.pairs, steps)
        return DropoutState(params=theta, opt_state=opt_state, buffer=buffer)

    def update(key: Array, state: DropoutState, pair: LabelledPairs) -> tuple[DropoutState, DropoutInfo]:
        buffer = append_pair(state.buffer, pair)
        theta, opt_state = train(key, state.params, state.opt_state, buffer.pairs, config.update_steps)
        info = DropoutInfo(loss=bt_loss(model, theta, buffer.pairs, beta))
        return DropoutState(params=theta, opt_state=opt_state, buffer=buffer), info

    def sample(key: Array, state: DropoutState, n: int) -> Array:
        return jax.vmap(lambda k: _dropout_params(k, state.params, weight_mask, rate))(jax.random.split(key, n))

    return PosteriorMethod(name="dropout", init=init, update=update, sample=sample, num_samples=config.num_samples)
