"""Shared pieces of the app tests: one tiny synthetic config and its compiled engine (so
sessions start in milliseconds), a tiny MuJoCo dataset file with simulator states, a
dataset without rewards, and a server subprocess helper. (The JAX compilation cache is the
whole test run's: tests/conftest.py.)"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("fastapi")
os.environ.setdefault("MUJOCO_GL", "egl")  # before anything imports MuJoCo (the HalfCheetah fixture)

from prefekf import RunConfig  # noqa: E402
from prefekf.app import AnnotationSession, Engine  # noqa: E402
from prefekf.app.records import annotation_task  # noqa: E402
from prefekf.data.datasets import make_synthetic, write_d4rl_hdf5  # noqa: E402

from apphelpers import TINY  # noqa: E402


@pytest.fixture(scope="session")
def tiny_config() -> RunConfig:
    return RunConfig(**TINY)


@pytest.fixture(scope="session")
def tiny_engine(tiny_config) -> Engine:
    return Engine(tiny_config, annotation_task(tiny_config, make_synthetic(seed=0)))


@pytest.fixture
def make_session(tmp_path, tiny_config, tiny_engine):
    opened = []

    def make(name="answers.db", **kw):
        kw.setdefault("annotator", "ann")
        s = AnnotationSession(tiny_config, tmp_path / name, engine=tiny_engine, **kw)
        opened.append(s)
        return s

    yield make
    for s in opened:
        try:
            s.close()
        except Exception:
            pass


@pytest.fixture(scope="session")
def server_env(jax_cache_dir) -> dict:
    """Environment of server subprocesses: the test run's JAX compilation cache (tests/conftest.py)."""
    return {"JAX_COMPILATION_CACHE_DIR": jax_cache_dir, "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0", "MUJOCO_GL": "egl"}


@pytest.fixture(scope="session")
def cheetah_file(tmp_path_factory) -> Path:
    """A small D4RL-schema file from HalfCheetah-v5 with infos/qpos and infos/qvel
    (6 episodes × 60 random-action steps)."""
    import gymnasium as gym

    env = gym.make("HalfCheetah-v5")
    rng = np.random.default_rng(0)
    obs, act, rew, qpos, qvel, tout = [], [], [], [], [], []
    for ep in range(6):
        o, _ = env.reset(seed=ep)
        for t in range(60):
            u = env.unwrapped
            qpos.append(u.data.qpos.copy())
            qvel.append(u.data.qvel.copy())
            a = rng.uniform(-1, 1, 6).astype(np.float32)
            o2, r, *_ = env.step(a)
            obs.append(o)
            act.append(a)
            rew.append(r)
            tout.append(t == 59)
            o = o2
    env.close()
    path = tmp_path_factory.mktemp("cheetah") / "halfcheetah-tiny.hdf5"
    n = len(obs)
    return write_d4rl_hdf5(path, np.asarray(obs), np.asarray(act), np.asarray(rew), np.zeros(n, bool), np.asarray(tout),
                           qpos=np.asarray(qpos), qvel=np.asarray(qvel), metadata={"env_id": "HalfCheetah-v5"}, compression=None)


@pytest.fixture(scope="session")
def rewardless_file(tmp_path_factory) -> Path:
    """A D4RL-schema file without a rewards field: a user's own trajectories."""
    import h5py

    ds = make_synthetic(seed=3)
    path = tmp_path_factory.mktemp("own") / "own.hdf5"
    with h5py.File(path, "w") as f:
        f["observations"] = ds.observations
        f["actions"] = np.zeros((ds.num_states, 2), np.float32)
        f["terminals"] = np.zeros(ds.num_states, bool)
        t = np.zeros(ds.num_states, bool)
        t[ds.starts + ds.lengths - 1] = True
        f["timeouts"] = t
    return path
