"""Image encoders: frame stacks ``uint8 [n, H, W, 3k]`` → embeddings ``[n, E]``.

Parameters are flat dicts of named arrays (``{"conv1.weight": …}``) in PyTorch's layouts
(convolutions ``[out, in, kh, kw]``, linear layers ``[out, in]``), the names a weights
file holds (:mod:`prefekf.learning.encoder_weights`). One exception: the conv encoder
computes on NHWC maps, so the input columns of its ``proj.weight`` follow the flattened
(h, w, c) order, where PyTorch's ``Flatten`` of NCHW maps gives (c, h, w); a weights file
holds PyTorch's order and is converted on load (:meth:`ConvEncoder.proj_from_torch`), a
run directory's ``encoder.npz`` holds the encoder's own. Two encoders (:data:`ENCODERS`):

- ``conv`` (:class:`ConvEncoder`, the default): sized for a CPU. Three convolutions with
  ReLU (``channels`` = 16, 32, 32): 4×4 patches at stride 4 (84 → 21 px; computed as one
  matrix product over the patches), then 3×3 at stride 2 twice (→ 10 → 4 px); a linear
  projection to ``embed_dim`` (256) and a LayerNorm. At 84 px with 3 stacked frames that
  is 1.75 M multiply-adds, 3.5 MFLOP a frame (:meth:`ConvEncoder.flops`), against ~60×
  that for DrQ's encoder.
- ``resnet18`` (:class:`~prefekf.maths.resnet18.ResNet18`): the paper's backbone (512-d).

**Normalisation layers.** The conv encoder's LayerNorm normalises each frame's
projection on its own, so it behaves the same in fine-tuning, filtering and scoring, and a
frame's embedding never depends on the other frames in its batch. ResNet18's BatchNorm
layers always use their stored running statistics (inference mode: the batch statistics
are never used and the running statistics never change); their scale and shift are
trained with the other weights during fine-tuning, and frozen with the backbone after it.

**Frame stacks.** The ``k`` frames (oldest first) are concatenated on the channel axis.
A weights file for single frames (``3`` input channels) is inflated to ``3k`` by tiling
its first convolution over the stack and dividing by ``k`` (a stack of ``k`` equal frames
then gives the single-frame response), as I3D inflates image weights to video.

Pixels enter as ``x / 255 − 0.5`` (the conv encoder) or with ImageNet's mean and
standard deviation per channel (ResNet18).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

__all__ = ["Params", "ConvEncoder", "ENCODERS", "make_encoder", "conv2d", "patch_conv", "layer_norm", "linear", "inflate_first_conv"]

Params = dict[str, Array]


def conv2d(x: Array, w: Array, b: Array | None, stride: int, padding: int | str) -> Array:
    """``x [n, H, W, C]`` (NHWC) with kernel ``w [O, C, kh, kw]`` (PyTorch layout)."""
    pad = padding if isinstance(padding, str) else [(padding, padding), (padding, padding)]
    y = jax.lax.conv_general_dilated(x, jnp.transpose(w, (2, 3, 1, 0)), (stride, stride), pad,
                                     dimension_numbers=("NHWC", "HWIO", "NHWC"))
    return y if b is None else y + b


def patch_conv(x: Array, w: Array, b: Array) -> Array:
    """A convolution whose stride equals its kernel (non-overlapping patches), as one
    matrix product: ``x [n, H, W, C]``, ``w [O, C, k, k]`` → ``[n, H // k, W // k, O]``
    (the same numbers as :func:`conv2d` with ``VALID`` padding)."""
    n, h, wd, c = x.shape
    k = w.shape[-1]
    x = x[:, : h - h % k, : wd - wd % k].reshape(n, h // k, k, wd // k, k, c)
    x = jnp.transpose(x, (0, 1, 3, 2, 4, 5)).reshape(n, h // k, wd // k, k * k * c)
    return x @ jnp.transpose(w, (2, 3, 1, 0)).reshape(k * k * c, -1) + b


def linear(x: Array, w: Array, b: Array) -> Array:
    """``x [..., in]`` with ``w [out, in]`` (PyTorch layout)."""
    return x @ w.T + b


def layer_norm(x: Array, scale: Array, shift: Array, eps: float = 1e-5) -> Array:
    mean = jnp.mean(x, axis=-1, keepdims=True)
    var = jnp.var(x, axis=-1, keepdims=True)
    return (x - mean) * jax.lax.rsqrt(var + eps) * scale + shift


def inflate_first_conv(w: np.ndarray, stack: int) -> np.ndarray:
    """A first convolution ``[O, 3, kh, kw]`` for single frames → ``[O, 3·stack, kh, kw]``
    (module docstring)."""
    return np.tile(np.asarray(w), (1, stack, 1, 1)) / stack


def _he(key: Array, shape: tuple[int, ...], fan_in: int) -> Array:
    return jax.random.normal(key, shape, jnp.float32) * jnp.sqrt(2.0 / fan_in)


@dataclass(frozen=True)
class ConvEncoder:
    """The CPU-sized convolutional encoder (module docstring).

    ``frame_stack`` k frames of ``image_size`` × ``image_size`` × 3 pixels in;
    ``embed_dim`` numbers out.
    """

    frame_stack: int = 3
    image_size: int = 84
    channels: tuple[int, ...] = (16, 32, 32)
    embed_dim: int = 256
    name: str = "conv"

    @property
    def layers(self) -> tuple[tuple[int, int, int, int], ...]:
        """Per convolution: (in channels, out channels, kernel, stride); padding 0."""
        kernels, strides = (4, 3, 3), (4, 2, 2)
        ins = (3 * self.frame_stack, *self.channels[:-1])
        n = len(self.channels)
        return tuple((ins[i], self.channels[i], kernels[min(i, 2)], strides[min(i, 2)]) for i in range(n))

    def _spatial(self) -> list[int]:
        size = self.image_size
        sizes = []
        for _, _, k, s in self.layers:
            size = (size - k) // s + 1
            if size < 1:
                raise ValueError(f"encoder: {self.image_size}-px frames are too small for {len(self.layers)} convolutions")
            sizes.append(size)
        return sizes

    @property
    def flat_dim(self) -> int:
        return self._spatial()[-1] ** 2 * self.channels[-1]

    def flops(self) -> int:
        """Floating-point operations of one frame stack's forward pass (2 per multiply-add)."""
        macs = sum(s * s * cout * cin * k * k for s, (cin, cout, k, _) in zip(self._spatial(), self.layers))
        return 2 * (macs + self.flat_dim * self.embed_dim)

    def proj_from_torch(self, w: np.ndarray) -> np.ndarray:
        """``proj.weight [E, C·s·s]`` of PyTorch's ``Flatten`` of NCHW maps (input columns in
        (c, h, w) order) → this encoder's, which flattens NHWC maps ((h, w, c) order)."""
        s, c = self._spatial()[-1], self.channels[-1]
        w = np.asarray(w)
        return np.ascontiguousarray(w.reshape(w.shape[0], c, s, s).transpose(0, 2, 3, 1).reshape(w.shape[0], -1))

    def proj_to_torch(self, w: np.ndarray) -> np.ndarray:
        """The inverse of :meth:`proj_from_torch`: this encoder's ``proj.weight`` in PyTorch's
        (c, h, w) column order."""
        s, c = self._spatial()[-1], self.channels[-1]
        w = np.asarray(w)
        return np.ascontiguousarray(w.reshape(w.shape[0], s, s, c).transpose(0, 3, 1, 2).reshape(w.shape[0], -1))

    def init(self, key: Array) -> Params:
        """He-normal convolutions and projection, zero biases, LayerNorm scale 1 and shift 0."""
        keys = jax.random.split(key, len(self.layers) + 1)
        p: Params = {}
        for i, ((cin, cout, k, _), kk) in enumerate(zip(self.layers, keys)):
            p[f"conv{i + 1}.weight"] = _he(kk, (cout, cin, k, k), cin * k * k)
            p[f"conv{i + 1}.bias"] = jnp.zeros((cout,), jnp.float32)
        p["proj.weight"] = _he(keys[-1], (self.embed_dim, self.flat_dim), self.flat_dim) / jnp.sqrt(2.0)
        p["proj.bias"] = jnp.zeros((self.embed_dim,), jnp.float32)
        p["norm.weight"] = jnp.ones((self.embed_dim,), jnp.float32)
        p["norm.bias"] = jnp.zeros((self.embed_dim,), jnp.float32)
        return p

    def apply(self, params: Params, stacks: Array) -> Array:
        """``uint8 [n, H, W, 3k] → [n, E]``."""
        x = stacks.astype(jnp.float32) / 255.0 - 0.5
        for i, (_, _, k, s) in enumerate(self.layers):
            w, b = params[f"conv{i + 1}.weight"], params[f"conv{i + 1}.bias"]
            x = jax.nn.relu(patch_conv(x, w, b) if k == s else conv2d(x, w, b, s, "VALID"))
        x = linear(x.reshape(x.shape[0], -1), params["proj.weight"], params["proj.bias"])
        return layer_norm(x, params["norm.weight"], params["norm.bias"])


def _resnet(**kw: Any) -> Any:
    from .resnet18 import ResNet18

    return ResNet18(**{k: v for k, v in kw.items() if k in ("frame_stack", "image_size")})


#: Encoder name → constructor taking ``frame_stack``, ``image_size``, ``channels``, ``embed_dim``.
ENCODERS: dict[str, Callable[..., Any]] = {
    "conv": lambda **kw: ConvEncoder(**kw),
    "resnet18": _resnet,
}


def make_encoder(name: str, *, frame_stack: int, image_size: int, channels: tuple[int, ...] = (16, 32, 32),
                 embed_dim: int = 256) -> Any:
    """The encoder ``name`` for frame stacks of ``frame_stack`` frames of ``image_size`` px."""
    if name not in ENCODERS:
        raise ValueError(f"encoder must be one of {sorted(ENCODERS)}, got {name!r}")
    return ENCODERS[name](frame_stack=frame_stack, image_size=image_size, channels=tuple(channels), embed_dim=embed_dim)
