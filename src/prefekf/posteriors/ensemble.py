"""DeepEnsemble: M independently initialised reward MLPs, each retrained on all data.

Paper (appendix "Baseline algorithms"): M = 5 networks with different weight
initialisations and different minibatch streams; Adam, lr 1e-4 (optax defaults), batch
8; 420 steps on the warm-up pairs; after every new label each member is trained by
gradient descent on *all* data seen so far (:mod:`prefekf.posteriors.retraining`).

Choices the paper leaves open, documented here:

- Steps per update: ``update_steps`` defaults to the warm-up count (420). It is the knob
  for the "same compute" experiment (:func:`~prefekf.posteriors.retraining.reduced_compute`).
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
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import Array

from ..common.fields import setting
from ..maths.reward_model import RewardMLP, bt_loss
from .base import PosteriorMethod
from .retraining import Retraining, RetrainState, TrainingConfig, make_optimizer, make_retraining_method, make_trainer

__all__ = ["EnsembleConfig", "EnsembleState", "EnsembleInfo", "make_ensemble"]

#: The ensemble's state: members ``params [M, P]``, Adam state with a leading member
#: axis, ``posterior = ()`` (the members are the samples), the pair buffer.
EnsembleState = RetrainState


@dataclass(frozen=True)
class EnsembleConfig(TrainingConfig):
    """DeepEnsemble hyperparameters, paper defaults.

    ``parallel=True`` trains the members together with ``vmap``; ``False`` trains them one
    after another (``lax.map``), which needs one member's memory instead of M (the paper's
    scaling runs).
    """

    num_members: int = setting(5, ge=1, help="Ensemble members M.")
    parallel: bool = setting(True, help="Train members together with vmap (False: one after another).")

    @property
    def num_samples(self) -> int:
        return self.num_members


class EnsembleInfo(NamedTuple):
    loss: Array      # mean over members of the BT NLL on all data after training
    loss_max: Array  # worst member's BT NLL on all data after training


def make_ensemble(model: RewardMLP, config: EnsembleConfig = EnsembleConfig(), *, beta: float = 1.0) -> PosteriorMethod:
    """DeepEnsemble behind the posterior-method protocol (see module docstring)."""
    m = config.num_members

    def loss_fn(theta, batch, key):
        del key
        return bt_loss(model, theta, batch, beta)

    def fit(key, params, buffer, previous):
        del key, previous
        losses = jax.vmap(lambda t: bt_loss(model, t, buffer.pairs, beta))(params)
        return (), EnsembleInfo(loss=jnp.mean(losses), loss_max=jnp.max(losses))

    def sample(key, params, posterior, n):
        del key, posterior  # the ensemble's "samples" are its members
        if n != m:
            raise ValueError(f"an ensemble of {m} members can only return n = {m} samples, got n = {n}")
        return params

    spec = Retraining(
        init_params=lambda key: jax.vmap(model.init)(jax.random.split(key, m)),
        trainer=make_trainer(lambda pairs: loss_fn, make_optimizer("adam", config.learning_rate), config.batch_size,
                             members=m, parallel=config.parallel),
        fit=fit,
        sample=sample,
    )
    return make_retraining_method("ensemble", spec, warmup_steps=config.warmup_steps, update_steps=config.update_steps, num_samples=m)
