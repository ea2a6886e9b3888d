"""Ensemble members are independent; dropout masks drop weights only."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from testkit import CAPACITY, MODEL, WARM_N, built, random_pairs
from prefekf.maths.reward_model import bt_loss
from prefekf.posteriors.dropout import dropout_params
from prefekf.posteriors.retraining import make_buffer, make_optimizer, make_trainer



def test_ensemble_members_differ_and_get_independent_minibatch_streams():
    pairs = make_buffer(random_pairs(jax.random.key(15), 3), 6).pairs  # 3 pairs < batch 8
    opt = make_optimizer("adam", 1e-2)
    theta = MODEL.init(jax.random.key(16))
    same = jnp.stack([theta] * 4)  # identical starting points: only the minibatch streams differ

    def loss_fn(t, batch, key):
        return bt_loss(MODEL, t, batch)

    par_trainer = make_trainer(lambda pairs: loss_fn, opt, 8, members=4, parallel=True)
    seq_trainer = make_trainer(lambda pairs: loss_fn, opt, 8, members=4, parallel=False)

    @jax.jit
    def train_both(key):
        par, _ = par_trainer.train(key, same, par_trainer.init(same), pairs, 20)
        seq, _ = seq_trainer.train(key, same, seq_trainer.init(same), pairs, 20)
        return par, seq

    out, seq = train_both(jax.random.key(17))
    dists = [float(jnp.max(jnp.abs(out[i] - out[j]))) for i in range(4) for j in range(i + 1, 4)]
    assert min(dists) > 1e-4, dists
    np.testing.assert_allclose(seq, out, atol=1e-5)  # the sequential (memory-saving) mode agrees

    b = built("ensemble")
    state = b.init(jax.random.key(18), random_pairs(jax.random.key(19), WARM_N), CAPACITY)
    members = b.sample(jax.random.key(0), state, 3)
    assert members.shape == (3, MODEL.num_params)
    assert min(float(jnp.max(jnp.abs(members[i] - members[j]))) for i in range(3) for j in range(i + 1, 3)) > 1e-2
    with pytest.raises(ValueError, match="3 members"):
        b.sample(jax.random.key(0), state, 5)


def test_dropout_masks_drop_weights_only_and_differ():
    b = built("dropout")
    state = b.init(jax.random.key(20), random_pairs(jax.random.key(21), WARM_N), CAPACITY)
    thetas = b.sample(jax.random.key(22), state, 50)
    wmask = MODEL.weight_mask()
    theta = np.asarray(state.params)
    t = np.asarray(thetas)
    np.testing.assert_array_equal(t[:, ~wmask], np.broadcast_to(theta[~wmask], (50, int((~wmask).sum()))))
    kept = t[:, wmask] != 0
    np.testing.assert_allclose(t[:, wmask][kept], np.broadcast_to(theta[wmask], kept.shape)[kept] / 0.7, rtol=1e-6)
    assert abs(1 - kept.mean() - 0.3) < 0.03  # dropout rate
    assert len({tuple(m) for m in kept}) == 50  # every mask different
    # the training loss uses a fresh mask per key
    a = dropout_params(jax.random.key(0), state.params, jnp.asarray(wmask), 0.3)
    b = dropout_params(jax.random.key(1), state.params, jnp.asarray(wmask), 0.3)
    assert not np.array_equal(a, b)


# The "retrain on all data" test. Warm-up: a ≻ b twice; one update: b ≻ a on the same
# segments. Trained on all three labels the BT optimum is p(a ≻ b) = 2/3; trained on the
# newest label only p → 0, on the warm-up only p → 1.



