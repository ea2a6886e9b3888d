"""The retrain-on-all-data combinator: buffer, minibatches, retraining, no warm-up."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from testkit import BETA, CAPACITY, MODEL, built, concat, random_pairs, row
from prefekf.maths.reward_model import pair_probs
from prefekf.posteriors.retraining import append_pair, make_buffer, sample_minibatch



def test_buffer_append_keeps_all_rows_and_saturates():
    warm = random_pairs(jax.random.key(0), 2)
    new = random_pairs(jax.random.key(1), 3)
    buf = make_buffer(warm, 4)
    assert int(buf.count) == 2 and buf.pairs.y.shape == (4,)
    np.testing.assert_array_equal(buf.pairs.w, [1, 1, 0, 0])
    for i in range(3):
        buf = jax.jit(append_pair)(buf, row(new, i))
    assert int(buf.count) == 4  # the third append is past capacity: dropped
    np.testing.assert_array_equal(buf.pairs.xa[:2], warm.xa)
    np.testing.assert_array_equal(buf.pairs.xa[2:], new.xa[:2])
    np.testing.assert_array_equal(buf.pairs.w, [1, 1, 1, 1])
    with pytest.raises(ValueError, match="capacity"):
        make_buffer(warm, 1)
    empty = make_buffer(jax.tree.map(lambda a: a[:0], warm), 3)
    assert int(empty.count) == 0 and float(jnp.sum(empty.pairs.w)) == 0.0


def test_minibatch_with_replacement_among_valid_rows():
    pairs = make_buffer(random_pairs(jax.random.key(0), 3), 10).pairs
    batch = sample_minibatch(jax.random.key(1), pairs, 64)
    np.testing.assert_array_equal(batch.w, np.ones(64))  # never a padding row
    # every drawn row is one of the three valid ones, and all three appear (with replacement)
    match = jnp.all(batch.xa[:, None] == pairs.xa[None, :3], axis=(2, 3))  # [64, 3]
    assert bool(jnp.all(jnp.sum(match, axis=1) == 1))
    assert bool(jnp.all(jnp.any(match, axis=0)))



@pytest.mark.parametrize("name", ["ensemble", "dropout", "laplace", "llmcmc"])
def test_update_retrains_on_all_data_so_far(name):
    b = built(name)
    base = random_pairs(jax.random.key(23), 1)
    warm = concat(base, base)._replace(y=jnp.ones(2))
    newest = row(base, 0)._replace(y=jnp.zeros(()))
    state = b.init(jax.random.key(24), warm, CAPACITY)
    state, info = b.update(jax.random.key(25), state, newest)

    assert int(state.buffer.count) == 3
    np.testing.assert_array_equal(state.buffer.pairs.y, [1, 1, 0, 0])
    np.testing.assert_array_equal(state.buffer.pairs.w, [1, 1, 1, 0])

    one = jax.tree.map(lambda a: a[None], newest)
    if name == "ensemble":
        probs = jax.vmap(lambda t: pair_probs(MODEL, t, one, BETA)[0])(state.params)  # every member
    elif name == "dropout":
        thetas = b.sample(jax.random.key(26), state, 200)
        probs = jnp.mean(jax.vmap(lambda t: pair_probs(MODEL, t, one, BETA)[0])(thetas))  # MC-dropout predictive
    else:
        probs = pair_probs(MODEL, state.params, one, BETA)[0]  # the MAP / trained network
    np.testing.assert_allclose(probs, 2 / 3, atol=0.12)
    np.testing.assert_allclose(info.loss, -(2 / 3 * np.log(2 / 3) + 1 / 3 * np.log(1 / 3)), atol=0.08)

    if name == "llmcmc":  # the chain's log-density also covers all three labels
        thetas = b.sample(jax.random.key(27), state, 50)
        pred = float(jnp.mean(jax.vmap(lambda t: pair_probs(MODEL, t, one, BETA)[0])(thetas)))
        assert 0.5 < pred < 0.9, pred
        # samples are the trained body with stored last-layer draws spliced in
        start, _ = MODEL.last_layer_slice
        np.testing.assert_array_equal(thetas[:, :start], jnp.broadcast_to(state.params[:start], (50, start)))
        assert len({tuple(np.asarray(t[start:])) for t in thetas}) == 50  # without replacement
        assert b.sample(jax.random.key(28), state, 60).shape == (60, MODEL.num_params)  # with replacement


@pytest.mark.parametrize("name", ["ensemble", "dropout", "laplace", "llmcmc"])
def test_no_warmup_mode(name):
    """τ = 0 (paper appendix "Reward learning without an initial dataset"): init on zero pairs (no training, an empty buffer), then learn."""
    b = built(name)
    state = b.init(jax.random.key(40), jax.tree.map(lambda a: a[:0], random_pairs(jax.random.key(41), 1)), CAPACITY)
    assert int(state.buffer.count) == 0
    state, info = b.update(jax.random.key(42), state, row(random_pairs(jax.random.key(43), 1), 0))
    assert int(state.buffer.count) == 1 and bool(jnp.isfinite(info.loss))
    thetas = b.sample(jax.random.key(44), state, b.method.num_samples)
    assert bool(jnp.all(jnp.isfinite(thetas)))


