"""Shared test builders (imported as ``testkit``; ``conftest`` is not a module name a test
can rely on, since every test folder may have its own): small models and random pairs, the methods compiled once per
session, synthetic tasks, and where the SOAR data are (tests using them skip without)."""

from __future__ import annotations

import dataclasses
import functools
from pathlib import Path
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import pytest

from prefekf.maths.reward_model import LabelledPairs, RewardMLP
from prefekf.posteriors import METHODS, PosteriorMethod, make_method

#: The SOAR tasks beside this checkout (../shared/data/soar); absent on a plain clone.
SOAR_ROOT = Path(__file__).resolve().parents[2] / "shared" / "data" / "soar"
SOAR_TASKS = {
    "eggplant": SOAR_ROOT / "scene_02_eggplant_wooden_bowl" / "put_the_purple_eggplant_in_the_brown_bowl",
    "drawer": SOAR_ROOT / "scene_05_drawer" / "close_the_drawer",
}
needs_soar = pytest.mark.skipif(not SOAR_ROOT.is_dir(), reason="SOAR data (../shared/data/soar) not present")

#: Settings of a tiny synthetic run (seconds on a CPU).
SMALL_RUN = dict(dataset="synthetic", segment_length=10, pool_size=500, test_size=200, budget=5, num_samples=8,
                 subspace_dim=20)


MODEL = RewardMLP(obs_dim=3, hidden=(8, 8))
SEG_LEN = 5


def random_pairs(key, n, seg_len=SEG_LEN, obs_dim=3, p_prefer=0.5) -> LabelledPairs:
    k1, k2, k3 = jax.random.split(key, 3)
    return LabelledPairs(
        xa=jax.random.normal(k1, (n, seg_len, obs_dim)),
        ma=jnp.ones((n, seg_len)),
        xb=jax.random.normal(k2, (n, seg_len, obs_dim)),
        mb=jnp.ones((n, seg_len)),
        y=jax.random.bernoulli(k3, p_prefer, (n,)).astype(jnp.float32),
        w=jnp.ones((n,)),
    )


def row(pairs: LabelledPairs, i: int) -> LabelledPairs:
    return jax.tree.map(lambda a: a[i], pairs)


def concat(*ps: LabelledPairs) -> LabelledPairs:
    return jax.tree.map(lambda *a: jnp.concatenate(a), *ps)


# One config per method for every MLP-level test below, built and jitted once per session
# (same shapes everywhere: 2 warm-up pairs, capacity 4), so the file compiles each method's
# init / update once. Learning rate and steps are raised so 3 labels are fitted tightly.
BETA = 1.5
WARM_N, CAPACITY = 2, 4
SHARED_OVERRIDES = {
    "ekf": dict(num_samples=6, subspace_dim=8),
    "ensemble": dict(num_members=3, learning_rate=1e-2, warmup_steps=300, update_steps=300),
    "dropout": dict(num_samples=6, learning_rate=1e-2, warmup_steps=300, update_steps=300),
    "laplace": dict(num_samples=6, learning_rate=1e-2, warmup_steps=300, update_steps=300),
    "llmcmc": dict(
        num_samples=50, learning_rate=1e-2, warmup_steps=300, update_steps=300,
        initial_warmup=100, initial_samples=200, update_warmup=20, update_samples=400,
    ),
}


class Built(NamedTuple):
    method: PosteriorMethod
    init: Callable
    update: Callable
    sample: Callable
    traces: list  # one entry per trace of ``update``


@functools.cache
def built(name: str) -> Built:
    overrides = dict(SHARED_OVERRIDES.get(name, {}))
    fields = {f.name for f in dataclasses.fields(METHODS[name][1])}
    overrides = {k: v for k, v in overrides.items() if k in fields}  # the EKF is edited elsewhere
    method = make_method(name, MODEL, beta=BETA, **overrides)
    traces: list = []

    def update(key, state, pair):
        traces.append(None)
        return method.update(key, state, pair)

    return Built(method, jax.jit(method.init, static_argnums=2), jax.jit(update), jax.jit(method.sample, static_argnums=2), traces)




def cli(args):
    """Invoke the ``prefekf`` command in-process; exceptions propagate (a traceback is a bug)."""
    from typer.testing import CliRunner

    from prefekf.cli import app

    return CliRunner().invoke(app, [str(a) for a in args], catch_exceptions=False)


def one_line_error(res, needle, code=2):
    """The command refused with one ``error:`` line (rich may wrap it) naming ``needle``."""
    text = res.output.strip()
    assert res.exit_code == code, text
    assert "Traceback" not in text and needle in text, text
    assert text.startswith("error:") and len(text.splitlines()) <= 3, text
