"""Reward kernels against the vmap reference, a NumPy float64 model of bf16 rounding, and
direct pair probabilities; CPU detection and precision switches on fake inputs."""

import jax
import jax.numpy as jnp
import ml_dtypes
import numpy as np
import pytest

from prefekf.maths.scoring import state_rewards as kernels
from prefekf.maths.scoring.state_rewards import (
    KernelError,
    cpu_has_bf16_matmul,
    plan_blocks,
    resolve_precision,
    state_rewards,
)
from prefekf.maths.reward_model import RewardMLP, segment_returns
from prefekf.data.pair_scoring import PairIndex, make_pair_prob_fn
from prefekf.data.pair_scoring import state_rewards as reference_rewards

MODEL = RewardMLP(obs_dim=17)
G, S = 6, 768


@pytest.fixture(scope="module")
def data():
    th = jax.vmap(MODEL.init)(jax.random.split(jax.random.key(0), G))
    th = th + 0.1 * jax.random.normal(jax.random.key(1), th.shape)  # nonzero biases
    x = jax.random.normal(jax.random.key(2), (S, 17))
    return th, x, np.asarray(reference_rewards(MODEL, th, x, 256))


@pytest.mark.parametrize("layout,chunk,group", [("rows", 256, 1), ("rows", S, 2), ("cols", 384, 3), ("cols", S, 1)])
def test_float32_kernel_equals_reference(data, layout, chunk, group):
    th, x, ref = data
    got = np.asarray(jax.jit(lambda t, x: state_rewards(MODEL, t, x, chunk, layout=layout, group=group))(th, x))
    np.testing.assert_allclose(got, ref, rtol=1e-5, atol=1e-5 * np.abs(ref).max())


@pytest.mark.parametrize("hidden,act", [((32,), "tanh"), ((16, 24, 8), "relu")])
def test_float32_kernel_other_architectures(hidden, act):
    model = RewardMLP(obs_dim=5, hidden=hidden, activation=act)
    th = jax.vmap(model.init)(jax.random.split(jax.random.key(3), 4)) + 0.05
    x = jax.random.normal(jax.random.key(4), (96, 5))
    ref = np.asarray(reference_rewards(model, th, x, 32))
    for layout in kernels.LAYOUTS:
        got = np.asarray(state_rewards(model, th, x, 32, layout=layout))
        np.testing.assert_allclose(got, ref, rtol=1e-5, atol=1e-5 * np.abs(ref).max(), err_msg=layout)


def _numpy_bf16_rewards(theta: np.ndarray, x: np.ndarray) -> np.ndarray:
    """The bf16 recipe in float64: first layer exact, hidden activations and W₂ rounded to
    bfloat16 before their product, head exact."""
    bf = lambda a: a.astype(ml_dtypes.bfloat16).astype(np.float64)
    (w1, b1, _, _), (w2, b2, _, _), (w3, b3, _, _) = [
        (theta[w:b].reshape(i, o), theta[b : b + o], i, o) for w, b, i, o in MODEL.layer_slices
    ]
    h = np.maximum(x @ w1 + b1, 0.0).astype(np.float32)  # the kernel rounds h to f32 first
    h = np.maximum(bf(h) @ bf(w2) + b2, 0.0)
    return (h @ w3)[:, 0] + b3[0]


@pytest.mark.parametrize("layout", kernels.LAYOUTS)
def test_bfloat16_kernel_within_tolerance(data, layout):
    th, x, ref = data
    got = np.asarray(jax.jit(lambda t, x: state_rewards(MODEL, t, x, 384, precision="bfloat16", layout=layout))(th, x))
    scale = np.abs(ref).max()
    err = np.abs(got - ref)
    assert err.max() <= 1e-2 * scale and err.mean() <= 2e-3 * scale  # the stated bf16 tolerance
    assert err.max() > 1e-5 * scale  # bf16 really engaged (negative control)


def test_bfloat16_rows_kernel_is_the_stated_rounding(data):
    """Rows layout: exactly "round h₁ and W₂ to bf16, accumulate in f32", up to f32
    summation order; h₁ computed in a different order can sit on the other side of a bf16
    rounding boundary now and then (one bf16 ulp of one activation), hence the quantile."""
    th, x, ref = data
    got = np.asarray(jax.jit(lambda t, x: state_rewards(MODEL, t, x, 384, precision="bfloat16"))(th, x))
    model = np.stack([_numpy_bf16_rewards(np.asarray(t, np.float64), np.asarray(x, np.float64)) for t in th])
    scale = np.abs(ref).max()
    diff = np.abs(got - model)
    assert np.quantile(diff, 0.999) <= 2e-5 * scale and diff.max() <= 2e-3 * scale
    assert np.quantile(np.abs(got - ref), 0.5) > 10 * np.quantile(diff, 0.5)  # the model explains the bf16 error


def test_pair_probs_float32_and_bfloat16_against_direct_returns():
    rng = np.random.default_rng(5)
    model = RewardMLP(obs_dim=4, hidden=(64, 64))
    states = rng.standard_normal((400, 4)).astype(np.float32)
    n, length = 50, 10
    a0, b0 = rng.integers(0, 400 - length, n), rng.integers(0, 400 - length, n)
    index = PairIndex(states, np.arange(400) == 0, a0, a0 + length - 1, b0, b0 + length - 1)
    th = jax.vmap(model.init)(jax.random.split(jax.random.key(6), 4))
    seg = lambda s0: jnp.asarray(states[s0[:, None] + np.arange(length)])
    ones = jnp.ones((n, length))
    want = np.stack([np.asarray(jax.nn.sigmoid(0.2 * (segment_returns(model, t, seg(a0), ones) - segment_returns(model, t, seg(b0), ones))))
                     for t in th], axis=-1)
    for prec, atol in (("float32", 2e-6), ("bfloat16", 5e-3)):
        got = np.asarray(jax.jit(make_pair_prob_fn(model, index, beta=0.2, model_chunk=2, state_chunk=96, precision=prec))(th))
        np.testing.assert_allclose(got, want, atol=atol, err_msg=prec)


def test_cpu_detection_from_flags(tmp_path):
    def info(flags):
        p = tmp_path / f"cpuinfo_{len(flags)}"
        p.write_text(f"processor\t: 0\nmodel name\t: Test CPU\nflags\t\t: fpu sse2 {flags}\n\n")
        return str(p)

    assert cpu_has_bf16_matmul(info("avx512f amx_bf16 amx_tile")) is True
    assert cpu_has_bf16_matmul(info("avx512f avx512_bf16")) is True
    assert cpu_has_bf16_matmul(info("avx2 avx512f avx512_fp16")) is False
    assert cpu_has_bf16_matmul(str(tmp_path / "missing")) is False


def test_precision_switch(monkeypatch):
    monkeypatch.delenv("PREFEKF_SCORING_PRECISION", raising=False)
    assert resolve_precision("float32") == "float32" and resolve_precision("bfloat16") == "bfloat16"
    assert resolve_precision("auto") == ("bfloat16" if cpu_has_bf16_matmul() else "float32")
    monkeypatch.setenv("PREFEKF_SCORING_PRECISION", "float32")
    assert resolve_precision("auto") == "float32"
    assert resolve_precision("bfloat16") == "bfloat16"  # an explicit choice wins over the variable
    monkeypatch.setenv("PREFEKF_SCORING_PRECISION", "fp8")
    with pytest.raises(KernelError, match="PREFEKF_SCORING_PRECISION"):
        resolve_precision("auto")
    with pytest.raises(KernelError, match="precision"):
        resolve_precision("half")


def test_plan_blocks_and_bad_arguments(data):
    assert plan_blocks(49627, 4096) == (3824, 49712)
    assert plan_blocks(100, 4096) == (112, 112)
    assert plan_blocks(10, 4096) == (10, 10)
    assert plan_blocks(8192, 4096) == (4096, 8192)
    th, x, _ = data
    with pytest.raises(KernelError, match="layout"):
        state_rewards(MODEL, th, x, 256, layout="diagonal")
    with pytest.raises(KernelError, match="state_chunk"):
        state_rewards(MODEL, th, x, 500)
    with pytest.raises(KernelError, match="group"):
        state_rewards(MODEL, th, x, 256, group=4)
