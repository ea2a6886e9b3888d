"""Per-state rewards of M reward networks on CPU, laid out for the matrix units.

The pool scorer (:mod:`prefekf.data.pair_scoring`) needs r[m, s] = r_{θ_m}(x_s) for M ≈ 100
sampled networks on S ≈ 50,000 touched states: 2·(17·64 + 64·64 + 64)·S·M ≈ 52 GFLOP of
small products (17→64→64→1), 78 % of them in the 64×64 hidden layer. XLA's CPU backend
(YNNPACK fusions in jax 0.10) runs 2-D dots well and batched dots over a model axis
badly (``vmap`` over models becomes a batched dot; batched bf16 × bf16 → f32 dots are
refused), so both layouts here are a sequential ``lax.map`` over models and over blocks
of C states, with 2-D products inside:

- ``"rows"`` (default): states on rows, per block ``[C, D+1]·[D+1, H]``, ``[C, H]·[H, H]``;
- ``"cols"``: the transpose, states on the lanes, ``[H, D+1]·[D+1, C]``, ``[H, H]·[H, C]``
  (slower here; in bfloat16 XLA runs this operand order as a float32 product and, under
  its excess-precision rule, may skip rounding the activations: fewer rounding errors,
  no speed-up).

The first layer's bias rides in its product ([x, 1] [W₁; b₁], the ones column is added
once per call) and the 1-wide output layer is a float32 multiply-reduce, so per block the
only separate elementwise passes are the hidden biases and ReLUs. Blocks of a few thousand
states beat whole-S products (cache) and smaller blocks (per-call overhead); stacking
several models' first layers into one wider product, block-diagonal products over a few
models, and several models per map step were all slower (``benchmarks/bench_scoring.py``;
BENCHMARKS.md, "Amortised scoring and bfloat16").

Precision (``precision=``): ``"float32"`` everywhere, or ``"bfloat16"``: the inputs of
the hidden-to-hidden products (weights and activations) are rounded to bfloat16 and
accumulated in float32 (``preferred_element_type``), so biases, ReLU inputs, the first
layer (K = D + 1, too thin to gain from AMX here: measured slower in bf16) and the output
stay float32. ``"auto"`` picks bfloat16 only where the CPU has bf16 matrix instructions
(``amx_bf16`` or ``avx512_bf16`` in ``/proc/cpuinfo``, :func:`cpu_has_bf16_matmul`);
the environment variable ``PREFEKF_SCORING_PRECISION`` (``float32`` | ``bfloat16``)
overrides ``"auto"``. bfloat16 keeps 8 significand bits (relative rounding 2⁻⁹ per
input); the resulting reward error is bounded in ``tests/test_state_rewards.py`` and its effect
on the chosen query measured in the benchmark.

Nothing is jitted here; the caller jits.
"""

from __future__ import annotations

import functools
import os

import jax
import jax.numpy as jnp
from jax import Array

from ..reward_model import ACTIVATIONS, RewardMLP

__all__ = [
    "PRECISIONS",
    "LAYOUTS",
    "KernelError",
    "cpu_has_bf16_matmul",
    "resolve_precision",
    "compute_dtype",
    "plan_blocks",
    "state_rewards",
]

#: Accepted ``precision`` values.
PRECISIONS = ("float32", "bfloat16", "auto")
#: Accepted ``layout`` values (see the module docstring).
LAYOUTS = ("rows", "cols")
_BF16_FLAGS = ("amx_bf16", "avx512_bf16")
_ENV = "PREFEKF_SCORING_PRECISION"


class KernelError(ValueError):
    """An invalid kernel setting; the message names the argument and the value."""


@functools.cache
def cpu_has_bf16_matmul(cpuinfo: str = "/proc/cpuinfo") -> bool:
    """True if the CPU lists ``amx_bf16`` or ``avx512_bf16`` among its flags.

    False where the file is missing or unreadable (non-Linux, containers without /proc)."""
    try:
        with open(cpuinfo, encoding="utf-8", errors="replace") as f:
            for line in f:
                if line.startswith("flags"):
                    flags = set(line.split(":", 1)[-1].split())
                    return any(fl in flags for fl in _BF16_FLAGS)
    except OSError:
        return False
    return False


def resolve_precision(precision: str) -> str:
    """``"float32"`` or ``"bfloat16"`` for a value in :data:`PRECISIONS`.

    ``"auto"``: the environment variable ``PREFEKF_SCORING_PRECISION`` if set, else
    bfloat16 exactly when :func:`cpu_has_bf16_matmul`."""
    if precision not in PRECISIONS:
        raise KernelError(f"precision must be one of {list(PRECISIONS)}, got {precision!r}")
    if precision != "auto":
        return precision
    forced = os.environ.get(_ENV, "").strip()
    if forced:
        if forced not in ("float32", "bfloat16"):
            raise KernelError(f"{_ENV} must be 'float32' or 'bfloat16', got {forced!r}")
        return forced
    return "bfloat16" if cpu_has_bf16_matmul() else "float32"


def compute_dtype(precision: str):
    """The dtype of the products' inputs: jnp.float32 or jnp.bfloat16."""
    return jnp.bfloat16 if resolve_precision(precision) == "bfloat16" else jnp.float32


def plan_blocks(num_states: int, state_chunk: int) -> tuple[int, int]:
    """(block size C, padded S) for S states in the fewest blocks of about
    ``state_chunk`` states, C rounded up to a multiple of 16 (S = 49,627, chunk 4,096 →
    13 blocks of 3,824: 0.2 % padding, against 7 % when padding S to a multiple of the
    chunk)."""
    if num_states < 1 or state_chunk < 1:
        raise KernelError(f"need num_states >= 1 and state_chunk >= 1, got {num_states} and {state_chunk}")
    n_blocks = -(-num_states // state_chunk)
    c = -(-num_states // n_blocks)
    c = -(-c // 16) * 16 if c > 16 else c
    return c, c * n_blocks


def _layers(model: RewardMLP, theta: Array) -> list[tuple[Array, Array]]:
    """(W ``[in, out]``, b ``[out]``) per layer from one flat θ ``[P]``."""
    return [(theta[w:b].reshape(i, o), theta[b : b + o]) for w, b, i, o in model.layer_slices]


def _augment(states: Array) -> Array:
    """[x, 1] ``[S, D + 1]`` float32: the first layer's bias rides in its product."""
    x = states.astype(jnp.float32)
    return jnp.concatenate([x, jnp.ones((x.shape[0], 1), x.dtype)], axis=1)


def _mlp_rows(model: RewardMLP, theta: Array, xa: Array, dtype) -> Array:
    """r(x) for one model, states on rows: ``[x, 1] [C, D + 1] → [C]`` float32.

        h_1 = act([x, 1] [W_1; b_1])                  float32 (K = D + 1 is small)
        h_l = act(h_{l−1} W_l + b_l),  l = 2 … L−1    inputs in dtype, accumulated in f32
        r   = Σ_j h_{L−1, j} w_{L, j} + b_L           float32 multiply-reduce"""
    act = ACTIVATIONS[model.activation]
    (w1, b1), *hidden, (w_out, b_out) = _layers(model, theta)
    h = act(jnp.dot(xa, jnp.concatenate([w1, b1[None]]), preferred_element_type=jnp.float32))
    for w, b in hidden:
        h = act(jnp.dot(h.astype(dtype), w.astype(dtype), preferred_element_type=jnp.float32) + b)
    return jnp.sum(h * w_out[:, 0], axis=-1) + b_out[0]


def _mlp_cols(model: RewardMLP, theta: Array, xat: Array, dtype) -> Array:
    """r(x) for one model, states on columns: ``[x, 1]ᵀ [D + 1, C] → [C]`` float32 (the
    transpose of :func:`_mlp_rows`: h_lᵀ = act(W_lᵀ h_{l−1}ᵀ + b_l))."""
    act = ACTIVATIONS[model.activation]
    (w1, b1), *hidden, (w_out, b_out) = _layers(model, theta)
    h = act(jnp.dot(jnp.concatenate([w1, b1[None]]).T, xat, preferred_element_type=jnp.float32))
    for w, b in hidden:
        h = act(jnp.dot(w.T.astype(dtype), h.astype(dtype), preferred_element_type=jnp.float32) + b[:, None])
    return jnp.sum(h * w_out, axis=0) + b_out[0]


def state_rewards(
    model: RewardMLP,
    thetas: Array,
    states: Array,
    state_chunk: int,
    *,
    precision: str = "float32",
    layout: str = "rows",
    group: int = 1,
) -> Array:
    """r_{θ_g}(x_s) for a group of models: ``thetas [G, P], states [S, D] → [G, S]`` float32.

    Same contract as :func:`prefekf.data.pair_scoring.state_rewards` (S divisible by
    ``state_chunk``; pad before calling): a sequential ``lax.map`` over the G models, and
    inside it over blocks of ``state_chunk`` states (one block when ``state_chunk >= S``).
    ``group`` models share one map step as independent chains (G divisible by it; XLA
    may overlap their products). ``precision`` and ``layout``: see the module docstring.
    """
    if layout not in LAYOUTS:
        raise KernelError(f"layout must be one of {list(LAYOUTS)}, got {layout!r}")
    g, s = thetas.shape[0], states.shape[0]
    if state_chunk < 1 or s % min(state_chunk, s):
        raise KernelError(f"state_chunk={state_chunk} must be >= 1 and divide the {s} states (pad first)")
    if group < 1 or g % group:
        raise KernelError(f"group={group} must be >= 1 and divide the {g} models")
    dtype = compute_dtype(precision)
    c = min(state_chunk, s)
    blocks = _augment(states).reshape(s // c, c, states.shape[-1] + 1)
    mlp = _mlp_rows
    if layout == "cols":
        blocks, mlp = jnp.swapaxes(blocks, 1, 2), _mlp_cols
    if blocks.shape[0] == 1:
        one = lambda theta: mlp(model, theta, blocks[0], dtype)
    else:
        one = lambda theta: jax.lax.map(lambda xb: mlp(model, theta, xb, dtype), blocks).reshape(-1)
    if group == 1:
        return jax.lax.map(one, thetas)
    step = lambda th: jnp.stack([one(th[i]) for i in range(group)])
    return jax.lax.map(step, thetas.reshape(g // group, group, -1)).reshape(g, s)
