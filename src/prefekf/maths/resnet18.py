"""ResNet18 (He et al. 2016) as a frame-stack encoder: the paper's backbone (appendix
"Reward learning from pixel data": ImageNet ResNet18, embedding 512).

Parameter names and layouts are torchvision's (``conv1.weight [64, 3, 7, 7]``,
``bn1.{weight,bias,running_mean,running_var}``, ``layer{1-4}.{0,1}.{conv1,bn1,conv2,bn2}.*``,
``layer{2-4}.0.downsample.{0,1}.*``; ``fc.*`` is not used), so a torchvision checkpoint
converts name for name (``scripts/convert_torchvision_resnet18.py``). The first
convolution takes the ``3k`` channels of a ``k``-frame stack
(:func:`~prefekf.maths.image_encoder.inflate_first_conv` for single-frame weights).

BatchNorm is in inference mode in every phase: ``y = (x − running_mean) / √(running_var
+ 1e−5) · weight + bias`` with the stored statistics (see
:mod:`prefekf.maths.image_encoder`, "Normalisation layers"); ``running_*`` are held
fixed, ``weight`` / ``bias`` are trainable. Input: ImageNet's per-channel mean and
standard deviation, repeated over the stack. Output: global average pool, 512 numbers.
At 84 px: ~0.5 GFLOP a frame (:meth:`ResNet18.flops`).
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from .image_encoder import Params, conv2d

__all__ = ["ResNet18", "FROZEN_SUFFIXES"]

#: Parameters that never train (BatchNorm's running statistics).
FROZEN_SUFFIXES = ("running_mean", "running_var")
_MEAN = np.array([0.485, 0.456, 0.406], np.float32)
_STD = np.array([0.229, 0.224, 0.225], np.float32)
_WIDTHS = (64, 128, 256, 512)


def _bn(x: Array, p: Params, name: str) -> Array:
    scale = p[f"{name}.weight"] * jax.lax.rsqrt(jax.lax.stop_gradient(p[f"{name}.running_var"]) + 1e-5)
    return (x - jax.lax.stop_gradient(p[f"{name}.running_mean"])) * scale + p[f"{name}.bias"]


def _block(x: Array, p: Params, name: str, stride: int) -> Array:
    y = jax.nn.relu(_bn(conv2d(x, p[f"{name}.conv1.weight"], None, stride, 1), p, f"{name}.bn1"))
    y = _bn(conv2d(y, p[f"{name}.conv2.weight"], None, 1, 1), p, f"{name}.bn2")
    if f"{name}.downsample.0.weight" in p:
        x = _bn(conv2d(x, p[f"{name}.downsample.0.weight"], None, stride, 0), p, f"{name}.downsample.1")
    return jax.nn.relu(x + y)


@dataclass(frozen=True)
class ResNet18:
    """ResNet18 over ``frame_stack``-frame stacks of ``image_size`` px (module docstring)."""

    frame_stack: int = 3
    image_size: int = 84
    name: str = "resnet18"

    @property
    def embed_dim(self) -> int:
        return 512

    def _convs(self) -> list[tuple[str, int, int, int]]:
        """(name, in, out, kernel) of every convolution, in order."""
        out = [("conv1", 3 * self.frame_stack, 64, 7)]
        cin = 64
        for li, w in enumerate(_WIDTHS, start=1):
            for bi in range(2):
                name = f"layer{li}.{bi}"
                out += [(f"{name}.conv1", cin if bi == 0 else w, w, 3), (f"{name}.conv2", w, w, 3)]
                if bi == 0 and li > 1:
                    out.append((f"{name}.downsample.0", cin, w, 1))
            cin = w
        return out

    def init(self, key: Array) -> Params:
        """He-normal convolutions; BatchNorm weight 1, bias 0, running mean 0, variance 1."""
        p: Params = {}
        convs = self._convs()
        for (name, cin, cout, k), kk in zip(convs, jax.random.split(key, len(convs))):
            p[f"{name}.weight"] = jax.random.normal(kk, (cout, cin, k, k), jnp.float32) * jnp.sqrt(2.0 / (cin * k * k))
            bn = name.replace("conv", "bn") if not name.endswith("downsample.0") else name[:-1] + "1"
            p[f"{bn}.weight"] = jnp.ones((cout,), jnp.float32)
            p[f"{bn}.bias"] = jnp.zeros((cout,), jnp.float32)
            p[f"{bn}.running_mean"] = jnp.zeros((cout,), jnp.float32)
            p[f"{bn}.running_var"] = jnp.ones((cout,), jnp.float32)
        return p

    def flops(self) -> int:
        size, total = self.image_size, 0
        size = (size + 1) // 2  # conv1, stride 2
        total += size * size * 64 * 3 * self.frame_stack * 49
        size = (size + 1) // 2  # max pool
        cin = 64
        for li, w in enumerate(_WIDTHS, start=1):
            if li > 1:
                size = (size + 1) // 2
            total += size * size * w * 9 * (cin + 3 * w) + (size * size * w * cin if li > 1 else 0)
            cin = w
        return 2 * total

    def apply(self, params: Params, stacks: Array) -> Array:
        """``uint8 [n, H, W, 3k] → [n, 512]``."""
        mean, std = np.tile(_MEAN, self.frame_stack), np.tile(_STD, self.frame_stack)
        x = (stacks.astype(jnp.float32) / 255.0 - mean) / std
        x = jax.nn.relu(_bn(conv2d(x, params["conv1.weight"], None, 2, 3), params, "bn1"))
        x = jax.lax.reduce_window(x, -jnp.inf, jax.lax.max, (1, 3, 3, 1), (1, 2, 2, 1), [(0, 0), (1, 1), (1, 1), (0, 0)])
        for li in range(1, 5):
            for bi in range(2):
                x = _block(x, params, f"layer{li}.{bi}", 2 if (bi == 0 and li > 1) else 1)
        return jnp.mean(x, axis=(1, 2))
