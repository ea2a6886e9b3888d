"""Pair probabilities for M sampled models over a large set of queries, efficiently.

Instead of a forward pass per (query, model, timestep), each step evaluates each
sampled model once on the unique states the queries touch, turns per-state rewards into
segment returns with prefix sums, and reads every query's two returns from them:

    r[m, s]  = r_{θ_m}(x_s)                        [M, S]   (S unique states)
    c[m, s]  = Σ_{s' ≤ s, same run} r[m, s']       inclusive prefix sum, restarting at
                                                   every run/trajectory start, so values
                                                   stay small (float32-safe)
    R[m, q]  = c[m, end_q] − (c[m, start_q] − r[m, start_q])
    p[q, m]  = σ(β (R_a − R_b))                    model axis last for the scores

Memory stays bounded: models are processed in groups (``model_chunk``) with a
sequential ``lax.map``, states in blocks (``state_chunk``), so the peak is
O(model_chunk · (S + state_chunk · width) + Q · M), independent of M·S.

:func:`make_pair_prob_fn` computes r with :func:`prefekf.maths.scoring.state_rewards.state_rewards` (one
model at a time, 2-D products on state blocks, optional bfloat16 products); the
:func:`state_rewards` here is the plain ``vmap`` reference it is tested against.
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from ..maths.scoring import state_rewards as blocks
from ..maths.reward_model import RewardMLP
from .pairs import QuerySet, touched_states

__all__ = ["PairIndex", "build_pair_index", "state_rewards", "segmented_cumsum", "make_pair_prob_fn"]


class PairIndex(NamedTuple):
    """Compact indexing of a query set: states ``[S, D]`` (normalised), ``reset [S]`` and
    per query the compact start/end (inclusive) of both segments ``[Q]``."""

    states: np.ndarray
    reset: np.ndarray
    a_first: np.ndarray
    a_last: np.ndarray
    b_first: np.ndarray
    b_last: np.ndarray


def build_pair_index(norm_states: np.ndarray, qs: QuerySet, traj_starts: np.ndarray) -> PairIndex:
    rows, reset, remap = touched_states(norm_states.shape[0], [qs], traj_starts)
    a0 = remap[qs.a_start]
    b0 = remap[qs.b_start]
    return PairIndex(
        states=norm_states[rows],
        reset=reset,
        a_first=a0,
        a_last=a0 + qs.a_len - 1,
        b_first=b0,
        b_last=b0 + qs.b_len - 1,
    )


def state_rewards(model: RewardMLP, thetas: Array, states: Array, state_chunk: int) -> Array:
    """r_{θ_m}(x_s) for a group of models: ``thetas [G, P], states [S, D] → [G, S]``.

    ``states`` must have S divisible by ``state_chunk`` (pad before calling)."""
    blocks = states.reshape(-1, state_chunk, states.shape[-1])

    def one_block(x):  # [C, D] -> [G, C]
        return jax.vmap(model.reward, in_axes=(0, None))(thetas, x)

    out = jax.lax.map(one_block, blocks)  # [S/C, G, C]
    return jnp.moveaxis(out, 1, 0).reshape(thetas.shape[0], -1)


def segmented_cumsum(r: Array, reset: Array) -> Array:
    """Inclusive prefix sum along the last axis that restarts where ``reset`` is True."""

    def combine(left, right):
        lv, lf = left
        rv, rf = right
        return jnp.where(rf, rv, lv + rv), lf | rf

    flags = jnp.broadcast_to(reset, r.shape)
    c, _ = jax.lax.associative_scan(combine, (r, flags), axis=-1)
    return c


def make_pair_prob_fn(
    model: RewardMLP,
    index: PairIndex,
    *,
    beta: float = 1.0,
    model_chunk: int = 10,
    state_chunk: int = 8192,
    precision: str = "float32",
) -> Callable[[Array], Array]:
    """Return ``f(thetas [M, P]) -> probs [Q, M]`` for the indexed queries (pure, jittable).

    Models are processed in groups of G = the largest divisor of M that is <= ``model_chunk``
    (M = 15, chunk 10 → G = 5), so every group has the same shape. States are split into
    the fewest blocks of about ``state_chunk`` (:func:`prefekf.maths.scoring.state_rewards.plan_blocks`).
    ``precision``: ``"float32"`` | ``"bfloat16"`` | ``"auto"`` (bfloat16 products with
    float32 accumulation where the CPU has bf16 matrix units; :mod:`prefekf.maths.scoring.state_rewards`),
    resolved once here."""
    precision = blocks.resolve_precision(precision)
    s = index.states.shape[0]
    state_chunk, padded = blocks.plan_blocks(max(s, 1), int(state_chunk))
    pad = padded - s if s else 0
    states = jnp.asarray(np.pad(index.states, ((0, pad), (0, 0)), mode="edge"))
    reset = jnp.asarray(np.pad(index.reset, (0, pad), constant_values=True))
    a_first, a_last = jnp.asarray(index.a_first), jnp.asarray(index.a_last)
    b_first, b_last = jnp.asarray(index.b_first), jnp.asarray(index.b_last)

    def group_probs(thetas):  # [G, P] -> [G, Q]
        r = blocks.state_rewards(model, thetas, states, state_chunk, precision=precision)
        c = segmented_cumsum(r, reset)
        excl = c - r
        ra = c[:, a_last] - excl[:, a_first]
        rb = c[:, b_last] - excl[:, b_first]
        return jax.nn.sigmoid(beta * (ra - rb))

    def f(thetas: Array) -> Array:
        m = thetas.shape[0]
        g = max(d for d in range(1, min(model_chunk, m) + 1) if m % d == 0)
        out = jax.lax.map(group_probs, thetas.reshape(m // g, g, -1))  # [M/G, G, Q]
        return out.reshape(m, -1).T

    return f
