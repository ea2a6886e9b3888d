"""The ``halfcheetah-replay`` recipe (medium-replay style): composition, noise, policy ids,
determinism, its cache identity, and that adding it left the mixed recipe's arrays as
they were (golden hashes computed with the recipe before the replay mix existed)."""

from __future__ import annotations

import dataclasses
import hashlib

import h5py
import numpy as np
import pytest

from prefekf.datasets import BUILTIN_TASKS, list_builtin
from prefekf.datasets import mujoco_generated as mg
from prefekf.datasets.mujoco_recipe import MIXES, generate_arrays, recipe_identity

SMALL = dict(search_iters=3, search_pop=4, search_horizon=30, max_episode_steps=100)


def _digest(arrays):
    h = hashlib.sha256()
    for k in sorted(arrays):
        h.update(k.encode())
        h.update(np.ascontiguousarray(arrays[k]).tobytes())
    return h.hexdigest()[:16]


@pytest.mark.parametrize("name,digest", [("halfcheetah-mixed", "1b405e1b81e35b22"), ("hopper-mixed", "0cc0876dcde89129")])
def test_mixed_recipes_arrays_are_unchanged(name, digest):
    recipe = dataclasses.replace(mg.GENERATED_TASKS[name], search_iters=2, search_pop=4, search_horizon=30, max_episode_steps=60)
    arrays, md = generate_arrays(name, 0, 400, recipe)
    assert _digest(arrays) == digest
    assert "mix" not in recipe_identity(name, 0, 400, recipe)  # cached mixed files keep their identity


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
    assert path.name.startswith("halfcheetah-replay-seed0-n2000-r1-")  # its own cache file, never a mixed task's
