"""LLMCMC: gradient-trained reward MLP, then NUTS over the last layer's parameters only.

Paper (SPEC §3, appendix "Baselines"): train the entire network by gradient descent on all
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
from typing import Any, Callable, NamedTuple

import blackjax
import jax
import jax.numpy as jnp
import numpy as np
from blackjax.adaptation.base import get_filter_adapt_info_fn
from blackjax.adaptation.step_size import dual_averaging_adaptation
from jax import Array

from ..models import LabelledPairs, RewardMLP, bt_log_likelihood, bt_loss
from .base import PosteriorMethod
from .training import PairBuffer, append_pair, make_buffer, make_optimizer, train_steps

__all__ = ["LLMCMCConfig", "LLMCMCState", "LLMCMCInfo", "make_llmcmc"]


@dataclass(frozen=True)
class LLMCMCConfig:
    """Last-layer NUTS hyperparameters, paper defaults (see module docstring)."""

    num_samples: int = 100
    learning_rate: float = 1e-4
    batch_size: int = 8
    warmup_steps: int = 420
    update_steps: int = 420
    initial_warmup: int = 500
    initial_samples: int = 500
    update_warmup: int = 20
    update_samples: int = 500
    prior_std: float = 1.0
    target_accept: float = 0.8
    initial_step_size: float = 1.0
    max_num_doublings: int = 10


class LLMCMCState(NamedTuple):
    params: Array               # [P]     gradient-trained network (body = feature map)
    opt_state: Any              # Adam state of the network training
    buffer: PairBuffer          # all labelled pairs so far
    step_size: Array            # scalar  last adapted NUTS step size
    inverse_mass_matrix: Array  # [K]     last adapted diagonal inverse mass matrix
    samples: Array              # [M, K]  thinned last-layer draws of the latest chain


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


def _run_nuts(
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


def _last_layer_design(model: RewardMLP, theta: Array, pairs: LabelledPairs, beta: float) -> Array:
    """Design rows g_i ``[n, K]`` with l_i = g_i·φ for the last layer φ = θ[last_layer_slice]."""
    fa = jnp.sum(model.features(theta, pairs.xa) * pairs.ma[..., None], axis=-2)  # [n, H]
    fb = jnp.sum(model.features(theta, pairs.xb) * pairs.mb[..., None], axis=-2)
    ones = (jnp.sum(pairs.ma, axis=-1) - jnp.sum(pairs.mb, axis=-1))[..., None]
    return beta * jnp.concatenate([fa - fb, ones], axis=-1)


def _last_layer_logdensity(design: Array, y: Array, w: Array, prior_std: float) -> Callable[[Array], Array]:
    """φ ↦ Σ_i w_i log p(y_i | σ(g_i·φ)) − ||φ||²/(2 σ_p²)  (unnormalised log posterior)."""

    def logdensity(phi: Array) -> Array:
        return jnp.sum(w * bt_log_likelihood(design @ phi, y)) - 0.5 * jnp.sum(phi**2) / prior_std**2

    return logdensity


def _thin_indices(num_draws: int, m: int) -> np.ndarray:
    """m indices evenly spaced over [0, num_draws) (repeats when m > num_draws)."""
    return np.round(np.linspace(0, num_draws - 1, m)).astype(np.int32)


def make_llmcmc(model: RewardMLP, config: LLMCMCConfig = LLMCMCConfig(), *, beta: float = 1.0) -> PosteriorMethod:
    """Last-layer NUTS behind the posterior-method protocol (see module docstring)."""
    if config.initial_samples < 1 or config.update_samples < 1:
        raise ValueError("initial_samples and update_samples must be >= 1")
    if config.num_samples < 1:
        raise ValueError(f"num_samples must be >= 1, got {config.num_samples}")
    if config.prior_std <= 0:
        raise ValueError(f"prior_std must be > 0, got {config.prior_std}")
    optimizer = make_optimizer("adam", config.learning_rate)
    start, _ = model.last_layer_slice
    m = config.num_samples

    def loss_fn(theta, batch, key):
        del key
        return bt_loss(model, theta, batch, beta)

    def train(key, theta, opt_state, pairs, num_steps):
        theta, opt_state, _ = train_steps(
            key, theta, opt_state, pairs, num_steps=num_steps, batch_size=config.batch_size, loss_fn=loss_fn, optimizer=optimizer
        )
        return theta, opt_state

    def posterior(theta, buffer):
        design = _last_layer_design(model, theta, buffer.pairs, beta)
        return _last_layer_logdensity(design, buffer.pairs.y, buffer.pairs.w, config.prior_std)

    def finish(theta, opt_state, buffer, res: NUTSResult):
        idx = _thin_indices(res.samples.shape[0], m)
        state = LLMCMCState(
            params=theta,
            opt_state=opt_state,
            buffer=buffer,
            step_size=res.step_size,
            inverse_mass_matrix=res.inverse_mass_matrix,
            samples=res.samples[idx],
        )
        info = LLMCMCInfo(
            loss=bt_loss(model, theta, buffer.pairs, beta),
            acceptance_rate=res.acceptance_rate,
            num_divergent=res.num_divergent,
            step_size=res.step_size,
            mean_num_steps=res.mean_num_steps,
        )
        return state, info

    def init(key: Array, warmup: LabelledPairs, capacity: int = 0) -> LLMCMCState:
        buffer = make_buffer(warmup, max(capacity, int(warmup.y.shape[0])))
        k_init, k_train, k_mcmc = jax.random.split(key, 3)
        theta = model.init(k_init)
        opt_state = optimizer.init(theta)
        steps = config.warmup_steps if warmup.y.shape[0] > 0 else 0
        theta, opt_state = train(k_train, theta, opt_state, buffer.pairs, steps)
        res = _run_nuts(
            k_mcmc,
            posterior(theta, buffer),
            theta[start:],
            config.initial_warmup,
            config.initial_samples,
            target_accept=config.target_accept,
            initial_step_size=config.initial_step_size,
            max_num_doublings=config.max_num_doublings,
        )
        state, _ = finish(theta, opt_state, buffer, res)
        return state

    def update(key: Array, state: LLMCMCState, pair: LabelledPairs) -> tuple[LLMCMCState, LLMCMCInfo]:
        buffer = append_pair(state.buffer, pair)
        k_train, k_mcmc = jax.random.split(key)
        theta, opt_state = train(k_train, state.params, state.opt_state, buffer.pairs, config.update_steps)
        res = _run_nuts(
            k_mcmc,
            posterior(theta, buffer),
            theta[start:],
            config.update_warmup,
            config.update_samples,
            step_size=state.step_size,
            inverse_mass_matrix=state.inverse_mass_matrix,
            target_accept=config.target_accept,
            max_num_doublings=config.max_num_doublings,
        )
        return finish(theta, opt_state, buffer, res)

    def sample(key: Array, state: LLMCMCState, n: int) -> Array:
        idx = jax.random.choice(key, m, (n,), replace=n > m)
        return jax.vmap(lambda phi: state.params.at[start:].set(phi))(state.samples[idx])

    return PosteriorMethod(name="llmcmc", init=init, update=update, sample=sample, num_samples=m)
