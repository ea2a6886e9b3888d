"""The generation recipes: pinned arrays of every built-in MuJoCo task (small settings),
the same arrays whatever SIMD kernels NumPy dispatches on this CPU, and the
``halfcheetah-replay`` recipe (medium-replay style): composition, noise, policy ids,
determinism and its cache identity."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import subprocess
import sys

import h5py
import numpy as np
import pytest

from prefekf.data.datasets import BUILTIN_TASKS, list_builtin
from prefekf.data.datasets import mujoco_generated as mg
from prefekf.data.datasets.mujoco_recipe import MIXES, RECIPE_VERSION, generate_arrays, recipe_identity

SMALL = dict(search_iters=3, search_pop=4, search_horizon=30, max_episode_steps=100)
PINNED = dict(search_iters=2, search_pop=4, search_horizon=30, max_episode_steps=60)
#: sha256 prefixes of the arrays of generate_arrays(name, 0, 400, PINNED settings), recipe version 2
DIGESTS = {"halfcheetah-mixed": "8b6984a1c0a4c7fb", "hopper-mixed": "0cc0876dcde89129", "walker2d-mixed": "1661dea5ed94fff9",
           "halfcheetah-replay": "b48e7af97e81d26a"}


def _digest(arrays):
    h = hashlib.sha256()
    for k in sorted(arrays):
        h.update(k.encode())
        h.update(np.ascontiguousarray(arrays[k]).tobytes())
    return h.hexdigest()[:16]


def _pinned_digest(name: str) -> str:
    recipe = dataclasses.replace(mg.GENERATED_TASKS[name], **PINNED)
    return _digest(generate_arrays(name, 0, 400, recipe)[0])


@pytest.mark.parametrize("name", sorted(DIGESTS))
def test_recipe_arrays_are_unchanged(name):
    assert _pinned_digest(name) == DIGESTS[name]
    recipe = dataclasses.replace(mg.GENERATED_TASKS[name], **PINNED)
    assert ("mix" in recipe_identity(name, 0, 400, recipe)) == (recipe.mix != "mixed")  # mixed files keep their identity


def test_arrays_do_not_depend_on_numpys_simd_kernels():
    """The generator's own arithmetic must not change with the CPU: NumPy picks float64
    sin/tanh/exp kernels at run time (AVX2, AVX-512, SVML), so the same run with every
    dispatch target this CPU supports switched off must give the same arrays."""
    from numpy._core._multiarray_umath import __cpu_dispatch__, __cpu_features__

    found = [f for f in __cpu_dispatch__ if __cpu_features__.get(f)]
    code = ("import json, sys; sys.path.insert(0, sys.argv[1]); import test_datasets_replay as t; "
            "print(json.dumps({n: t._pinned_digest(n) for n in ('halfcheetah-mixed', 'walker2d-mixed')}))")
    env = {**os.environ, "NPY_DISABLE_CPU_FEATURES": " ".join(found)}
    r = subprocess.run([sys.executable, "-c", code, os.path.dirname(__file__)], env=env, capture_output=True, text=True, check=True)
    baseline_only = json.loads(r.stdout.strip().splitlines()[-1])
    assert baseline_only == {n: DIGESTS[n] for n in baseline_only}, f"with NPY_DISABLE_CPU_FEATURES={' '.join(found)!r}"


def test_replay_composition_noise_policies_and_determinism(tmp_path):
    assert "halfcheetah-replay" in BUILTIN_TASKS and any(b["name"] == "halfcheetah-replay" for b in list_builtin())
    ds = mg.load_generated("halfcheetah-replay", num_states=2000, cache_dir=tmp_path, **SMALL)
    md = ds.metadata
    assert md["mix"] == "replay" and md["env_id"] == "HalfCheetah-v5"
    comp = md["composition"]
    for group, share in MIXES["replay"]:
        assert comp[group]["states"] == pytest.approx(share * 2000, abs=100), group
    path = mg.cached_path("halfcheetah-replay", num_states=2000, cache_dir=tmp_path, **SMALL)
    with h5py.File(path, "r") as f:
        eps, pol = f["infos/epsilon"][()], f["infos/policy"][()]
        arrays = {k: f[k][()] for k in ("observations", "actions", "rewards")}
    random = pol == -1
    assert np.all(eps[random] == 1.0) and np.all(eps[~random] <= 0.1)
    cand = (pol >= 0) & (pol < SMALL["search_iters"])
    assert cand.sum() == comp["candidate"]["states"] and (pol == SMALL["search_iters"]).sum() == comp["best"]["states"]
    assert len(np.unique(pol[cand])) == SMALL["search_iters"]  # the candidates span the whole search
    again, _ = generate_arrays("halfcheetah-replay", 0, 2000, dataclasses.replace(mg.GENERATED_TASKS["halfcheetah-replay"], **SMALL))
    for k, v in arrays.items():
        np.testing.assert_array_equal(np.asarray(again[k]).astype(v.dtype), v, err_msg=k)
    assert path.name.startswith(f"halfcheetah-replay-seed0-n2000-r{RECIPE_VERSION}-")  # its own cache file, never a mixed task's
