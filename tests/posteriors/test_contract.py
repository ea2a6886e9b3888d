"""One contract test over every registered posterior method (jit once, finite outputs,
shapes, determinism), plus the registry."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from testkit import CAPACITY, MODEL, WARM_N, built, random_pairs, row
from prefekf.posteriors import METHODS, PosteriorMethod, make_method, reduced_compute
from prefekf.posteriors.ensemble import EnsembleConfig


def test_registry_names_and_overrides():
    assert {"ensemble", "dropout", "laplace", "llmcmc"} <= set(METHODS)
    method = make_method("laplace", MODEL, num_samples=5, update_steps=7)
    assert isinstance(method, PosteriorMethod) and method.name == "laplace" and method.num_samples == 5
    assert make_method("ensemble", MODEL, num_samples=5).num_samples == 5  # "same M" alias
    with pytest.raises(ValueError, match=r"bogus.*'dropout'"):
        make_method("dropout", MODEL, bogus=1)
    with pytest.raises(ValueError, match="unknown posterior method"):
        make_method("nope", MODEL)
    cfg = reduced_compute(EnsembleConfig(), 12)
    assert cfg.update_steps == 12 and cfg.warmup_steps == 420


def test_the_maze_option_set_merges_nested_options_key_by_key():
    from prefekf.posteriors import method_config
    from prefekf.posteriors.ensemble import EnsembleConfig

    paper, maze = method_config("ekf"), method_config("ekf", defaults="maze")
    assert (paper.sgd.learning_rate, paper.obs_noise) == (3e-3, "fixed")
    assert (maze.sgd.learning_rate, maze.obs_noise) == (3e-4, "moment") and maze.sgd.num_steps == paper.sgd.num_steps
    given = method_config("ekf", {"sgd": {"num_steps": 50}, "obs_noise": "fixed"}, defaults="maze")
    assert (given.sgd.learning_rate, given.sgd.num_steps, given.obs_noise) == (3e-4, 50, "fixed")  # the set's lr stays
    assert method_config("ensemble", defaults="maze") == EnsembleConfig()  # the baselines keep their defaults


@pytest.mark.parametrize("name", sorted(METHODS))
def test_contract(name):
    b = built(name)
    n = b.method.num_samples if name == "ensemble" else 7
    warm = random_pairs(jax.random.key(30), WARM_N)
    new = random_pairs(jax.random.key(31), CAPACITY - WARM_N)

    def run(k_init, k_sample):
        state = b.init(k_init, warm, CAPACITY)
        infos = []
        for i in range(CAPACITY - WARM_N):
            state, info = b.update(jax.random.fold_in(k_init, i), state, row(new, i))
            infos.append(info)
        return state, infos, b.sample(k_sample, state, n)

    state, infos, thetas = run(jax.random.key(1), jax.random.key(2))
    assert len(b.traces) == 1  # update traced once for every call with these shapes
    assert thetas.shape == (n, MODEL.num_params)
    assert bool(jnp.all(jnp.isfinite(thetas)))
    for info in infos:
        for leaf in jax.tree.leaves(info):
            assert jnp.ndim(leaf) == 0 and bool(jnp.isfinite(leaf))
    for leaf in jax.tree.leaves(state):
        if jnp.issubdtype(jnp.asarray(leaf).dtype, jnp.floating):
            assert bool(jnp.all(jnp.isfinite(leaf)))

    _, _, again = run(jax.random.key(1), jax.random.key(2))
    np.testing.assert_array_equal(again, thetas)  # same seed, same result
    _, _, other_init = run(jax.random.key(3), jax.random.key(2))
    assert not np.allclose(other_init, thetas)
    other_sample = b.sample(jax.random.key(4), state, n)
    if name == "ensemble":
        np.testing.assert_array_equal(other_sample, thetas)  # the members themselves
    else:
        assert not np.allclose(other_sample, thetas)

