"""The reward model: an MLP r_θ(s) over normalised states, with a flat parameter vector.

Every posterior method works on the flat vector θ ∈ R^P so that subspaces
(θ = A z + θ*), ensembles (a stack of θ), dropout masks (θ ⊙ mask) and Laplace
samples all share one forward pass.

Bradley–Terry: p_θ(τ_a ≻ τ_b) = σ(β (R_θ(τ_a) − R_θ(τ_b))), R_θ(τ) = Σ_t r_θ(s_t).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

__all__ = [
    "ACTIVATIONS",
    "RewardMLP",
    "FittedMLP",
    "LabelledPairs",
    "segment_returns",
    "pair_logits",
    "pair_probs",
    "bt_log_likelihood",
    "bt_loss",
]

ACTIVATIONS = {
    "relu": jax.nn.relu,
    "tanh": jnp.tanh,
    "gelu": jax.nn.gelu,
    "leaky_relu": jax.nn.leaky_relu,
    "swish": jax.nn.swish,
}


class LabelledPairs(NamedTuple):
    """Labelled preference pairs with their (normalised) segment features.

    Batched form: leading axis ``n``; a single pair drops it. Padding rows carry
    ``w = 0`` so fixed-capacity buffers compile once.

    Fields:
        xa: ``[n, L, D]`` states of segment a.    ma: ``[n, L]`` 1.0 where a step is valid.
        xb: ``[n, L, D]`` states of segment b.    mb: ``[n, L]``.
        y:  ``[n]`` 1.0 if a ≻ b else 0.0.        w:  ``[n]`` 1.0 for real rows, 0.0 padding.
    """

    xa: Array
    ma: Array
    xb: Array
    mb: Array
    y: Array
    w: Array

    @property
    def size(self) -> int:
        return int(self.y.shape[0]) if self.y.ndim else 1


@dataclass(frozen=True)
class RewardMLP:
    """MLP ``obs_dim → hidden… → 1`` with a flat parameter vector.

    Layout of θ: for each layer, the weight matrix ``[in, out]`` (row-major) then the
    bias ``[out]``. Initialisation: LeCun-normal weights (variance 1/fan_in), zero biases.
    """

    obs_dim: int
    hidden: tuple[int, ...] = (64, 64)
    activation: str = "relu"
    #: θ* fitted outside the posterior method, or None (see :class:`FittedMLP`)
    fitted = None

    def __post_init__(self) -> None:
        if self.obs_dim < 1:
            raise ValueError(f"obs_dim must be >= 1, got {self.obs_dim}")
        if not self.hidden or any(h < 1 for h in self.hidden):
            raise ValueError(f"hidden layer widths must be >= 1, got {self.hidden}")
        if self.activation not in ACTIVATIONS:
            raise ValueError(f"activation must be one of {sorted(ACTIVATIONS)}, got {self.activation!r}")

    @property
    def layer_sizes(self) -> tuple[int, ...]:
        return (self.obs_dim, *self.hidden, 1)

    @property
    def layer_slices(self) -> tuple[tuple[int, int, int, int], ...]:
        """Per layer: (weight_start, bias_start, fan_in, fan_out) offsets into θ."""
        out, off = [], 0
        sizes = self.layer_sizes
        for fan_in, fan_out in zip(sizes[:-1], sizes[1:]):
            out.append((off, off + fan_in * fan_out, fan_in, fan_out))
            off += fan_in * fan_out + fan_out
        return tuple(out)

    @property
    def num_params(self) -> int:
        w, b, _, fan_out = self.layer_slices[-1]
        return b + fan_out

    @property
    def last_layer_slice(self) -> tuple[int, int]:
        """[start, stop) of the last layer's parameters (weights then bias) in θ."""
        w, _, _, _ = self.layer_slices[-1]
        return w, self.num_params

    def weight_mask(self) -> np.ndarray:
        """bool ``[P]``: True at weight entries, False at biases."""
        mask = np.zeros(self.num_params, dtype=bool)
        for w, b, _, _ in self.layer_slices:
            mask[w:b] = True
        return mask

    def init(self, key: Array) -> Array:
        """Fresh flat parameters ``[P]`` (float32)."""
        parts = []
        for k, (_, _, fan_in, fan_out) in zip(jax.random.split(key, len(self.layer_slices)), self.layer_slices):
            parts.append(jax.random.normal(k, (fan_in * fan_out,)) / jnp.sqrt(fan_in))
            parts.append(jnp.zeros((fan_out,)))
        return jnp.concatenate(parts).astype(jnp.float32)

    def features(self, theta: Array, x: Array) -> Array:
        """Penultimate activations ``[..., hidden[-1]]`` for states ``x [..., D]``."""
        act = ACTIVATIONS[self.activation]
        h = x
        for w, b, fan_in, fan_out in self.layer_slices[:-1]:
            h = act(h @ theta[w:b].reshape(fan_in, fan_out) + theta[b : b + fan_out])
        return h

    def reward(self, theta: Array, x: Array) -> Array:
        """Per-state reward r_θ(s): ``x [..., D] → [...]`` for one flat ``theta [P]``."""
        w, b, fan_in, _ = self.layer_slices[-1]
        h = self.features(theta, x)
        return (h @ theta[w:b].reshape(fan_in, 1) + theta[b])[..., 0]


@dataclass(frozen=True, eq=False)
class FittedMLP(RewardMLP):
    """A reward MLP whose warm-up fit happened before the posterior method: ``fitted``
    ``[P]`` is θ* (on image data the head fine-tuned with the backbone, paper appendix
    "Reward learning from pixel data"). PreferenceEKF's subspace is then centred on it
    without a further SGD warm-up; ``init`` still gives fresh parameters (ensemble members,
    dropout)."""

    fitted: Any = None


def segment_returns(model: RewardMLP, theta: Array, x: Array, m: Array) -> Array:
    """R_θ(τ) = Σ_t m_t r_θ(s_t): ``x [..., L, D], m [..., L] → [...]``."""
    return jnp.sum(model.reward(theta, x) * m, axis=-1)


def pair_logits(model: RewardMLP, theta: Array, pairs: LabelledPairs, beta: float = 1.0) -> Array:
    """β (R_θ(τ_a) − R_θ(τ_b)): ``[n]`` (or scalar for one pair)."""
    return beta * (segment_returns(model, theta, pairs.xa, pairs.ma) - segment_returns(model, theta, pairs.xb, pairs.mb))


def pair_probs(model: RewardMLP, theta: Array, pairs: LabelledPairs, beta: float = 1.0) -> Array:
    """p_θ(τ_a ≻ τ_b) = σ(logit)."""
    return jax.nn.sigmoid(pair_logits(model, theta, pairs, beta))


def bt_log_likelihood(logits: Array, y: Array) -> Array:
    """log p(y | logit) = y log σ(l) + (1 − y) log σ(−l), elementwise and stable."""
    return y * jax.nn.log_sigmoid(logits) + (1.0 - y) * jax.nn.log_sigmoid(-logits)


def bt_loss(model: RewardMLP, theta: Array, pairs: LabelledPairs, beta: float = 1.0) -> Array:
    """Weighted mean negative BT log-likelihood over the rows with ``w > 0``."""
    ll = bt_log_likelihood(pair_logits(model, theta, pairs, beta), pairs.y)
    return -jnp.sum(ll * pairs.w) / jnp.maximum(jnp.sum(pairs.w), 1.0)
