"""LLMCMC: gradient-trained reward MLP, then NUTS over the last layer's parameters only.

Paper (appendix "Baseline algorithms"): train the entire network by gradient descent on all
data seen so far, then run NUTS (blackjax) over the final layer; belief initialisation
uses 500 warm-up + 500 sampling iterations; each update builds a new log-density over all
data so far and runs 20 warm-up + 500 sampling iterations; M models are subsampled from
the iterates.

Last-layer model. With the body fixed, the reward is linear in φ = (W, b) ∈ R^K,
K = hidden[-1] + 1 (``model.last_layer_slice``): r(s) = f(s)·W + b, so each pair's BT
logit is l_i(φ) = g_i·φ with the precomputed design row

    g_i = β [ Σ_t m^a_t f(s^a_t) − Σ_t m^b_t f(s^b_t),  Σ_t m^a_t − Σ_t m^b_t ]   ``[K]``,

and the target is  log p(φ | D) = Σ_i w_i log p(y_i | σ(g_i·φ)) − ||φ||² / (2 σ_p²) + const.

Choices, documented:

- Prior: zero-mean isotropic Gaussian, σ_p = ``prior_std`` = 1.0 (the paper does not give
  one). Weakly informative relative to the LeCun-initialised last layer (std 1/√64).
- Network training: Adam lr 1e-4, batch 8, 420 steps on warm-up, ``update_steps`` (default
  420, the warm-up count, as the paper gives none) after each label, continuing from the
  current network and Adam state. Samples are spliced into this trained network's last
  layer; its body is the feature map.
- Warm-up: initially blackjax's Stan window adaptation (step size and diagonal inverse
  mass matrix) from the trained last layer. At each update the chain restarts from the
  retrained network's last layer (the body, hence the target, has moved, so the previous
  chain position belongs to another density); the 20 warm-up steps adapt only the step
  size (dual averaging from the last adapted step size) with the last adapted mass
  matrix held fixed — 20 draws are too
  few to re-estimate a K ≈ 65-dimensional mass matrix (Stan's schedule gives up on mass
  adaptation below 20 steps for the same reason).
- Thinning: the M = ``num_samples`` stored draws are evenly spaced over the sampling
  phase; ``sample(key, state, n)`` draws n of them without replacement (with replacement
  if n > M).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from ..common.fields import setting
from ..common.extras import require
from ..maths.reward_model import LabelledPairs, RewardMLP, bt_log_likelihood, bt_loss
from .base import PosteriorMethod
from .retraining import Retraining, RetrainState, TrainingConfig, make_optimizer, make_retraining_method, make_trainer

__all__ = ["LLMCMCConfig", "LLMCMCState", "LLMCMCInfo", "LastLayerChain", "NUTSResult", "make_llmcmc", "run_nuts", "last_layer_design",
           "last_layer_logdensity", "thin_indices"]


@dataclass(frozen=True)
class LLMCMCConfig(TrainingConfig):
    """Last-layer NUTS hyperparameters, paper defaults (see module docstring)."""

    num_samples: int = setting(100, ge=1, help="Thinned last-layer draws kept, M.")
    initial_warmup: int = setting(500, ge=0, help="NUTS warm-up steps at initialisation.")
    initial_samples: int = setting(500, ge=1, help="NUTS draws at initialisation.")
    update_warmup: int = setting(20, ge=0, help="NUTS step-size warm-up steps after each label.")
    update_samples: int = setting(500, ge=1, help="NUTS draws after each label.")
    prior_std: float = setting(1.0, gt=0.0, help="Prior std σ_p of the last layer.")
    target_accept: float = setting(0.8, gt=0.0, lt=1.0, help="NUTS target acceptance rate.")
    initial_step_size: float = setting(1.0, gt=0.0, help="Initial NUTS step size.")
    max_num_doublings: int = setting(10, ge=1, help="Maximum NUTS tree doublings.")


class LastLayerChain(NamedTuple):
    step_size: Array            # scalar  last adapted NUTS step size
    inverse_mass_matrix: Array  # [K]     last adapted diagonal inverse mass matrix
    samples: Array              # [M, K]  thinned last-layer draws of the latest chain


#: The LLMCMC state: the gradient-trained network ``params [P]`` (its body is the feature
#: map), Adam state, ``posterior`` = :class:`LastLayerChain`, the pair buffer.
LLMCMCState = RetrainState


class LLMCMCInfo(NamedTuple):
    loss: Array             # BT NLL of the gradient-trained network on all data
    acceptance_rate: Array  # mean NUTS acceptance rate over the sampling phase
    num_divergent: Array    # divergent transitions in the sampling phase
    step_size: Array        # step size used for sampling
    mean_num_steps: Array   # mean leapfrog steps per NUTS transition


class NUTSResult(NamedTuple):
    samples: Array              # [num_samples, d]
    position: Array             # [d] last position
    step_size: Array            # scalar
    inverse_mass_matrix: Array  # [d]
    acceptance_rate: Array      # mean over the sampling phase
    num_divergent: Array        # count over the sampling phase
    mean_num_steps: Array       # mean integration steps per transition


def run_nuts(
    key: Array,
    logdensity: Callable[[Array], Array],
    init_position: Array,
    num_warmup: int,
    num_samples: int,
    *,
    step_size: Array | None = None,
    inverse_mass_matrix: Array | None = None,
    target_accept: float = 0.8,
    initial_step_size: float = 1.0,
    max_num_doublings: int = 10,
) -> NUTSResult:
    """NUTS on an arbitrary log-density over a flat vector ``[d]``: warm-up, then sampling.

    Warm-up (``num_warmup`` static steps):
      - ``step_size is None``: Stan window adaptation (``blackjax.window_adaptation``) of the
        step size and a diagonal inverse mass matrix, started from ``initial_step_size``
        (and ``inverse_mass_matrix`` if given, else the identity).
      - otherwise: step-size dual averaging (target ``target_accept``) from ``step_size``
        with ``inverse_mass_matrix`` (default ones) fixed — the cheap re-tuning used after
        each new label.
    Sampling: ``num_samples`` (static) NUTS transitions in ``lax.scan`` with the adapted
    parameters. Returns all draws and the chain/adaptation state to resume from.
    """
    blackjax = require("blackjax", extra="mcmc", feature="the llmcmc method")
    from blackjax.adaptation.base import get_filter_adapt_info_fn
    from blackjax.adaptation.step_size import dual_averaging_adaptation

    d = init_position.shape[-1]
    k_warm, k_sample = jax.random.split(key)
    kernel = blackjax.nuts.build_kernel()

    if step_size is None:
        if num_warmup > 0:
            warmup = blackjax.window_adaptation(
                blackjax.nuts,
                logdensity,
                is_mass_matrix_diagonal=True,
                initial_inverse_mass_matrix=inverse_mass_matrix,
                initial_step_size=initial_step_size,
                target_acceptance_rate=target_accept,
                adaptation_info_fn=get_filter_adapt_info_fn(),
                max_num_doublings=max_num_doublings,
            )
            (state, params), _ = warmup.run(k_warm, init_position, num_steps=num_warmup)
            step_size, inverse_mass_matrix = params["step_size"], params["inverse_mass_matrix"]
        else:
            state = blackjax.nuts.init(init_position, logdensity)
            step_size = jnp.asarray(initial_step_size, init_position.dtype)
            if inverse_mass_matrix is None:
                inverse_mass_matrix = jnp.ones((d,), init_position.dtype)
    else:
        if inverse_mass_matrix is None:
            inverse_mass_matrix = jnp.ones((d,), init_position.dtype)
        state = blackjax.nuts.init(init_position, logdensity)
        if num_warmup > 0:
            da_init, da_update, da_final = dual_averaging_adaptation(target_accept)

            def adapt(carry, k):
                st, da = carry
                st, info = kernel(k, st, logdensity, jnp.exp(da.log_step_size), inverse_mass_matrix, max_num_doublings)
                return (st, da_update(da, info.acceptance_rate)), None

            (state, da), _ = jax.lax.scan(adapt, (state, da_init(step_size)), jax.random.split(k_warm, num_warmup))
            step_size = da_final(da)

    step_size = jnp.asarray(step_size, init_position.dtype)

    def draw(st, k):
        st, info = kernel(k, st, logdensity, step_size, inverse_mass_matrix, max_num_doublings)
        return st, (st.position, info.acceptance_rate, info.is_divergent, info.num_integration_steps)

    state, (samples, acc, div, nsteps) = jax.lax.scan(draw, state, jax.random.split(k_sample, num_samples))
    return NUTSResult(
        samples=samples,
        position=state.position,
        step_size=step_size,
        inverse_mass_matrix=inverse_mass_matrix,
        acceptance_rate=jnp.mean(acc),
        num_divergent=jnp.sum(div).astype(jnp.int32),
        mean_num_steps=jnp.mean(nsteps.astype(jnp.float32)),
    )


def last_layer_design(model: RewardMLP, theta: Array, pairs: LabelledPairs, beta: float) -> Array:
    """Design rows g_i ``[n, K]`` with l_i = g_i·φ for the last layer φ = θ[last_layer_slice]."""
    fa = jnp.sum(model.features(theta, pairs.xa) * pairs.ma[..., None], axis=-2)  # [n, H]
    fb = jnp.sum(model.features(theta, pairs.xb) * pairs.mb[..., None], axis=-2)
    ones = (jnp.sum(pairs.ma, axis=-1) - jnp.sum(pairs.mb, axis=-1))[..., None]
    return beta * jnp.concatenate([fa - fb, ones], axis=-1)


def last_layer_logdensity(design: Array, y: Array, w: Array, prior_std: float) -> Callable[[Array], Array]:
    """φ ↦ Σ_i w_i log p(y_i | σ(g_i·φ)) − ||φ||²/(2 σ_p²)  (unnormalised log posterior)."""

    def logdensity(phi: Array) -> Array:
        return jnp.sum(w * bt_log_likelihood(design @ phi, y)) - 0.5 * jnp.sum(phi**2) / prior_std**2

    return logdensity


def thin_indices(num_draws: int, m: int) -> np.ndarray:
    """m indices evenly spaced over [0, num_draws) (repeats when m > num_draws)."""
    return np.round(np.linspace(0, num_draws - 1, m)).astype(np.int32)


def make_llmcmc(model: RewardMLP, config: LLMCMCConfig = LLMCMCConfig(), *, beta: float = 1.0) -> PosteriorMethod:
    """Last-layer NUTS behind the posterior-method protocol (see module docstring)."""
    start, _ = model.last_layer_slice
    m = config.num_samples

    def loss_fn(theta, batch, key):
        del key
        return bt_loss(model, theta, batch, beta)

    def fit(key, theta, buffer, previous):
        design = last_layer_design(model, theta, buffer.pairs, beta)
        logdensity = last_layer_logdensity(design, buffer.pairs.y, buffer.pairs.w, config.prior_std)
        if previous is None:  # initialisation: full window adaptation
            steps, draws, tuning = config.initial_warmup, config.initial_samples, {"initial_step_size": config.initial_step_size}
        else:  # restart at the retrained last layer, re-adapt the step size only
            steps, draws = config.update_warmup, config.update_samples
            tuning = {"step_size": previous.step_size, "inverse_mass_matrix": previous.inverse_mass_matrix}
        res = run_nuts(key, logdensity, theta[start:], steps, draws, target_accept=config.target_accept,
                        max_num_doublings=config.max_num_doublings, **tuning)
        chain = LastLayerChain(step_size=res.step_size, inverse_mass_matrix=res.inverse_mass_matrix,
                               samples=res.samples[thin_indices(res.samples.shape[0], m)])
        info = LLMCMCInfo(loss=bt_loss(model, theta, buffer.pairs, beta), acceptance_rate=res.acceptance_rate,
                          num_divergent=res.num_divergent, step_size=res.step_size, mean_num_steps=res.mean_num_steps)
        return chain, info

    def sample(key, theta, chain, n):
        idx = jax.random.choice(key, m, (n,), replace=n > m)
        return jax.vmap(lambda phi: theta.at[start:].set(phi))(chain.samples[idx])

    spec = Retraining(
        init_params=model.init,
        trainer=make_trainer(lambda pairs: loss_fn, make_optimizer("adam", config.learning_rate), config.batch_size),
        fit=fit, sample=sample, fit_needs_key=True,
    )
    return make_retraining_method("llmcmc", spec, warmup_steps=config.warmup_steps, update_steps=config.update_steps, num_samples=m)
