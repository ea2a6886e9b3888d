"""MC (weight) dropout: one reward MLP trained with DropConnect, sampled with random masks.

Paper (appendix "Baseline algorithms"): weight-dropout probability p = 0.3 during both
training and inference; M = 100 masks for prediction; Adam lr 1e-4 (optax defaults),
batch 8, 420 steps on the warm-up pairs; after every label, gradient descent on all data
(:mod:`prefekf.posteriors.retraining`).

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
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import Array

from ..common.fields import setting
from ..maths.reward_model import RewardMLP, bt_loss
from .base import PosteriorMethod
from .retraining import Retraining, RetrainState, TrainingConfig, make_optimizer, make_retraining_method, make_trainer

__all__ = ["DropoutConfig", "DropoutState", "DropoutInfo", "make_dropout", "dropout_params"]

#: The dropout state: the unmasked network ``params [P]``, Adam state, ``posterior = ()``,
#: the pair buffer.
DropoutState = RetrainState


@dataclass(frozen=True)
class DropoutConfig(TrainingConfig):
    """MC-dropout hyperparameters, paper defaults."""

    num_samples: int = setting(100, ge=1, help="Dropout masks per acquisition/prediction M.")
    dropout_rate: float = setting(0.3, ge=0.0, lt=1.0, help="Weight-dropout probability p.")


class DropoutInfo(NamedTuple):
    loss: Array  # BT NLL of the unmasked network θ on all data after training


def dropout_params(key: Array, theta: Array, weight_mask: Array, rate: float) -> Array:
    """θ ⊙ s with s = Bernoulli(1 − p)/(1 − p) on weight entries, 1 on biases. ``[P] → [P]``."""
    if rate == 0.0:
        return theta
    keep = jax.random.bernoulli(key, 1.0 - rate, theta.shape)
    scale = jnp.where(weight_mask, keep.astype(theta.dtype) / (1.0 - rate), 1.0)
    return theta * scale


def make_dropout(model: RewardMLP, config: DropoutConfig = DropoutConfig(), *, beta: float = 1.0) -> PosteriorMethod:
    """MC dropout behind the posterior-method protocol (see module docstring)."""
    weight_mask = jnp.asarray(model.weight_mask())
    rate = float(config.dropout_rate)

    def loss_fn(theta, batch, key):
        return bt_loss(model, dropout_params(key, theta, weight_mask, rate), batch, beta)

    def fit(key, theta, buffer, previous):
        del key, previous
        return (), DropoutInfo(loss=bt_loss(model, theta, buffer.pairs, beta))

    def sample(key, theta, posterior, n):
        del posterior
        return jax.vmap(lambda k: dropout_params(k, theta, weight_mask, rate))(jax.random.split(key, n))

    spec = Retraining(
        init_params=model.init,
        trainer=make_trainer(lambda pairs: loss_fn, make_optimizer("adam", config.learning_rate), config.batch_size),
        fit=fit,
        sample=sample,
    )
    return make_retraining_method("dropout", spec, warmup_steps=config.warmup_steps, update_steps=config.update_steps,
                                  num_samples=config.num_samples)
