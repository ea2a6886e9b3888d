"""The image reward model: encoder shapes, jit, determinism, the patch convolution,
ResNet18, weights files (npz, safetensors, inflation, refusals), pooling, pretraining parts."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from prefekf.common.fields import ConfigError
from prefekf.maths.image_encoder import ConvEncoder, conv2d, inflate_first_conv, make_encoder, patch_conv
from prefekf.maths.image_model import FramePairs, ImageRewardModel, stack_frames
from prefekf.maths.resnet18 import ResNet18
from prefekf.maths.reward_model import RewardMLP
from prefekf.learning.encoder_weights import load_encoder_weights, read_weights, write_safetensors
from prefekf.learning.image_pretrain import info_nce, random_shift

TINY = dict(frame_stack=2, image_size=32, channels=(4, 8, 8), embed_dim=16)


def _frames(n, size=32, seed=0):
    return jnp.asarray(np.random.default_rng(seed).integers(0, 256, (n, size, size, 3), dtype=np.uint8))


def test_conv_encoder_shapes_jit_determinism_and_default_cost():
    enc = ConvEncoder(**TINY)
    p1, p2 = enc.init(jax.random.key(0)), enc.init(jax.random.key(0))
    assert all(np.array_equal(p1[k], p2[k]) for k in p1)
    x = jnp.concatenate([_frames(5), _frames(5, seed=1)], axis=-1)
    out = jax.jit(enc.apply)(p1, x)
    assert out.shape == (5, 16)
    np.testing.assert_allclose(out, enc.apply(p1, x), rtol=1e-5, atol=1e-5)
    np.testing.assert_array_equal(jax.jit(enc.apply)(p1, x), out)
    # the normalisation is per frame: an embedding does not depend on its batch
    np.testing.assert_allclose(enc.apply(p1, x[:2]), out[:2], rtol=1e-5, atol=1e-5)
    assert ConvEncoder().flops() <= 5e6


def test_patch_convolution_equals_the_strided_convolution():
    x = jax.random.normal(jax.random.key(1), (2, 12, 12, 6))
    w, b = jax.random.normal(jax.random.key(2), (5, 6, 4, 4)), jnp.arange(5.0)
    np.testing.assert_allclose(patch_conv(x, w, b), conv2d(x, w, b, 4, "VALID"), rtol=1e-4, atol=1e-4)


def test_resnet18_names_and_first_layer_inflation():
    net = ResNet18(frame_stack=3, image_size=32)
    p = jax.eval_shape(net.init, jax.random.key(0))
    assert p["conv1.weight"].shape == (64, 9, 7, 7) and "layer4.1.bn2.running_var" in p and "layer2.0.downsample.0.weight" in p
    assert sum(int(np.prod(v.shape)) for k, v in p.items() if "running" not in k) == 11_176_512 + 6 * 64 * 49  # torchvision less fc, conv1 over 9 channels
    w = np.random.default_rng(0).normal(size=(64, 3, 7, 7)).astype(np.float32)
    big = inflate_first_conv(w, 3)
    np.testing.assert_allclose(big.reshape(64, 3, 3, 7, 7).sum(1), w, rtol=1e-5)


@pytest.mark.slow
def test_resnet18_forward_shape_and_batch_independence():
    net = ResNet18(frame_stack=1, image_size=32)
    p = jax.jit(net.init)(jax.random.key(0))
    out = jax.jit(net.apply)(p, _frames(3))
    assert out.shape == (3, 512) and np.all(np.isfinite(out))
    np.testing.assert_allclose(net.apply(p, _frames(3)[:1]), out[:1], rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("suffix", [".npz", ".safetensors"])
def test_weights_files_round_trip_and_refusals(tmp_path, suffix):
    enc = make_encoder("conv", **TINY)
    template = enc.init(jax.random.key(3))
    arrays = {k: np.asarray(v) for k, v in template.items()}
    path = tmp_path / f"w{suffix}"
    if suffix == ".npz":
        np.savez(path, **arrays, **{"fc.weight": np.zeros((2, 2), np.float32)})
    else:
        write_safetensors(path, {**arrays, "fc.weight": np.zeros((2, 2), np.float32)})
    got = load_encoder_weights(path, enc, template)
    assert all(np.array_equal(got[k], arrays[k]) for k in arrays)
    single = {**arrays, "conv1.weight": arrays["conv1.weight"][:, :3]}
    np.savez(tmp_path / "single.npz", **single)
    inflated = load_encoder_weights(tmp_path / "single.npz", enc, template)["conv1.weight"]
    assert inflated.shape == arrays["conv1.weight"].shape
    bad = dict(arrays)
    bad.pop("proj.bias")
    np.savez(tmp_path / "missing.npz", **bad)
    with pytest.raises(ConfigError, match="no parameter 'proj.bias'"):
        load_encoder_weights(tmp_path / "missing.npz", enc, template)
    np.savez(tmp_path / "shape.npz", **{**arrays, "proj.bias": np.zeros(3, np.float32)})
    with pytest.raises(ConfigError, match="'proj.bias' has shape"):
        load_encoder_weights(tmp_path / "shape.npz", enc, template)
    with pytest.raises(ConfigError, match="no such file"):
        read_weights(tmp_path / "nothing.npz")


def _np_conv_nchw(x, w, b, stride):
    """A reference convolution on NCHW maps with a PyTorch OIHW kernel, padding 0."""
    from numpy.lib.stride_tricks import sliding_window_view

    k = w.shape[-1]
    win = sliding_window_view(x, (k, k), axis=(2, 3))[:, :, ::stride, ::stride]  # [n, C, H', W', k, k]
    return np.einsum("nchwij,ocij->nohw", win, w) + b[None, :, None, None]


def test_pytorch_layout_weights_give_the_pytorch_embedding(tmp_path):
    """A weights file in PyTorch's layouts (OIHW kernels, proj.weight's columns in the
    (c, h, w) order of Flatten on NCHW maps) gives the embedding a NumPy NCHW forward
    pass of the same weights computes (docs/pixels.md, "Where the encoder starts")."""
    enc = ConvEncoder(frame_stack=2, image_size=64, channels=(4, 8, 8), embed_dim=16)  # 64 → 16 → 7 → 3 px: s = 3
    rng = np.random.default_rng(7)
    template = jax.eval_shape(enc.init, jax.random.key(0))
    torch_w = {k: rng.normal(0.0, 0.3, v.shape).astype(np.float32) for k, v in template.items()}
    np.savez(tmp_path / "torch.npz", **torch_w)
    params = load_encoder_weights(tmp_path / "torch.npz", enc, template)
    np.testing.assert_array_equal(enc.proj_to_torch(params["proj.weight"]), torch_w["proj.weight"])
    stacks = np.random.default_rng(8).integers(0, 256, (3, 64, 64, 6), dtype=np.uint8)
    got = np.asarray(enc.apply({k: jnp.asarray(v) for k, v in params.items()}, jnp.asarray(stacks)))
    x = np.moveaxis(stacks.astype(np.float64) / 255.0 - 0.5, -1, 1)  # NCHW
    for i, (_, _, _, stride) in enumerate(enc.layers):
        x = np.maximum(_np_conv_nchw(x, torch_w[f"conv{i + 1}.weight"], torch_w[f"conv{i + 1}.bias"], stride), 0.0)
    assert x.shape[1:] == (8, 3, 3)
    h = x.reshape(3, -1) @ torch_w["proj.weight"].T + torch_w["proj.bias"]  # torch.nn.Flatten: (c, h, w)
    h = (h - h.mean(-1, keepdims=True)) / np.sqrt(h.var(-1, keepdims=True) + 1e-5) * torch_w["norm.weight"] + torch_w["norm.bias"]
    np.testing.assert_allclose(got, h, rtol=1e-4, atol=1e-4)
    unconverted = np.asarray(enc.apply({**{k: jnp.asarray(v) for k, v in params.items()},
                                        "proj.weight": jnp.asarray(torch_w["proj.weight"])}, jnp.asarray(stacks)))
    assert not np.allclose(unconverted, h, atol=1e-2)  # the permutation matters at s > 1


def _model(pooling):
    enc = ConvEncoder(**TINY)
    return ImageRewardModel(enc, RewardMLP(obs_dim=16, hidden=(8,)), pooling)


def test_image_model_sum_and_mean_pooling():
    frames = _frames(10)
    idx = jnp.asarray(np.stack([np.maximum(np.arange(6) - 1, 0), np.arange(6)], 1)[None].astype(np.int32))  # [1, 6, 2]
    mask = jnp.ones((1, 6))
    for pooling in ("sum", "mean"):
        m = _model(pooling)
        p = m.init(jax.random.key(0))
        e = m.embed(p["encoder"], frames, idx[0])
        ret = m.segment_returns(p, frames, idx, mask)
        want = m.head.reward(p["head"], e).sum() if pooling == "sum" else m.head.reward(p["head"], e.mean(0))
        np.testing.assert_allclose(ret[0], want, rtol=1e-5, atol=1e-5)
    pairs = FramePairs(idx, mask, idx[:, ::-1], mask, jnp.ones(1), jnp.ones(1))
    loss = _model("sum").bt_loss(_model("sum").init(jax.random.key(1)), frames, pairs, 0.1)
    assert np.isfinite(loss)
    assert stack_frames(frames, idx[0]).shape == (6, 32, 32, 6)


def test_pretraining_parts():
    x = jnp.asarray(np.arange(2 * 8 * 8 * 3, dtype=np.uint8).reshape(2, 8, 8, 3))
    shifted = random_shift(jax.random.key(0), x, pad=2)
    assert shifted.shape == x.shape and shifted.dtype == x.dtype
    z = jax.random.normal(jax.random.key(1), (8, 4))
    assert float(info_nce(z, z)) < float(info_nce(z, z[::-1]))
