"""Ground-truth rewards of the MuJoCo v5 tasks as vectorised functions of ``(s, a, s')``.

The environment reward needs the torso's x position, which the observation drops, so
these functions take the simulator state ``s = [qpos, qvel]`` (the built-in datasets
store it before every step as ``infos/qpos`` / ``infos/qvel``). Gymnasium 1.x v5
defaults (``gymnasium/envs/mujoco/*_v5.py``)::

    r(s, a, s') = w_f (x' − x) / dt − w_c ‖a‖² + h · healthy(s')

    HalfCheetah-v5: dt = 0.05,  w_c = 0.1,  h = 0 (no termination)
    Hopper-v5:      dt = 0.008, w_c = 1e-3, h = 1; healthy: 0.7 < z, |angle| < 0.2,
                    every entry of [qpos, qvel][2:] in (−100, 100)
    Walker2d-v5:    dt = 0.008, w_c = 1e-3, h = 1; healthy: 0.8 < z < 2, |angle| < 1

with ``x = qpos[0]``, ``z = qpos[1]``, ``angle = qpos[2]``, ``w_f = 1``. The observation
is ``[qpos[1:], qvel]`` (velocities clipped to ±10 for Hopper and Walker2d), so a
reward of observations can be evaluated on the same states (:func:`obs_from_state`).
"""

from __future__ import annotations

import os
from typing import Callable, NamedTuple

import jax
import numpy as np
from jax import Array

from .epic import RewardFn, epic_distance, sample_marginals, state_reward
from .transitions import load_sim_transitions, read_file_attrs

__all__ = ["MUJOCO_SPECS", "MujocoRewardSpec", "epic_to_true_reward", "obs_from_state", "sim_state", "true_reward_fn"]


class MujocoRewardSpec(NamedTuple):
    """Reward constants of one v5 task (module docstring)."""

    nq: int
    dt: float
    ctrl_cost: float
    healthy_reward: float = 0.0
    z_range: tuple[float, float] = (-np.inf, np.inf)
    angle_range: tuple[float, float] = (-np.inf, np.inf)
    state_range: tuple[float, float] | None = None
    obs_vel_clip: float | None = None


MUJOCO_SPECS: dict[str, MujocoRewardSpec] = {
    "HalfCheetah-v5": MujocoRewardSpec(nq=9, dt=0.05, ctrl_cost=0.1),
    "Hopper-v5": MujocoRewardSpec(
        nq=6, dt=0.008, ctrl_cost=1e-3, healthy_reward=1.0, z_range=(0.7, np.inf), angle_range=(-0.2, 0.2),
        state_range=(-100.0, 100.0), obs_vel_clip=10.0,
    ),
    "Walker2d-v5": MujocoRewardSpec(
        nq=9, dt=0.008, ctrl_cost=1e-3, healthy_reward=1.0, z_range=(0.8, 2.0), angle_range=(-1.0, 1.0),
        obs_vel_clip=10.0,
    ),
}


def _spec(env_id: str) -> MujocoRewardSpec:
    if env_id not in MUJOCO_SPECS:
        raise ValueError(f"env_id {env_id!r}: no closed-form reward (known: {', '.join(MUJOCO_SPECS)})")
    return MUJOCO_SPECS[env_id]


def sim_state(qpos: np.ndarray, qvel: np.ndarray) -> np.ndarray:
    """``[qpos, qvel]`` rows: ``[T, nq] , [T, nv] → float64 [T, nq + nv]``."""
    return np.concatenate([np.asarray(qpos, np.float64), np.asarray(qvel, np.float64)], axis=-1)


def _healthy(spec: MujocoRewardSpec, state: np.ndarray) -> np.ndarray:
    z, angle = state[:, 1], state[:, 2]
    ok = (spec.z_range[0] < z) & (z < spec.z_range[1]) & (spec.angle_range[0] < angle) & (angle < spec.angle_range[1])
    if spec.state_range is not None:
        lo, hi = spec.state_range
        ok &= np.all((lo < state[:, 2:]) & (state[:, 2:] < hi), axis=1)
    return ok


def true_reward_fn(env_id: str) -> RewardFn:
    """``(s [n, nq+nv], a [n, A], s' [n, nq+nv]) → r [n]`` for a v5 task (module docstring)."""
    spec = _spec(env_id)

    def reward(s: np.ndarray, a: np.ndarray, s2: np.ndarray) -> np.ndarray:
        s, a, s2 = np.asarray(s, np.float64), np.asarray(a, np.float64), np.asarray(s2, np.float64)
        r = (s2[:, 0] - s[:, 0]) / spec.dt - spec.ctrl_cost * np.sum(a**2, axis=-1)
        if spec.healthy_reward:
            r = r + spec.healthy_reward * _healthy(spec, s2)
        return r

    return reward


def obs_from_state(env_id: str, state: np.ndarray) -> np.ndarray:
    """The environment's observation of simulator states: ``[n, nq+nv] → float32 [n, obs_dim]``."""
    spec = _spec(env_id)
    state = np.asarray(state, np.float64)
    vel = state[:, spec.nq :]
    if spec.obs_vel_clip is not None:
        vel = np.clip(vel, -spec.obs_vel_clip, spec.obs_vel_clip)
    return np.concatenate([state[:, 1 : spec.nq], vel], axis=1).astype(np.float32)


def epic_to_true_reward(
    key: Array,
    learned_reward: Callable[[np.ndarray], np.ndarray],
    path: str | os.PathLike[str],
    *,
    gamma: float = 0.99,
    num_coverage: int = 10_000,
    num_samples: int = 256,
) -> float | None:
    """EPIC distance between a learned per-observation reward and the true reward of a
    D4RL-schema file that stores simulator states, or None where the true reward cannot
    be evaluated (no ``env_id`` with a closed form, no ``infos/qpos`` / ``infos/qvel``).

    Coverage: ``num_coverage`` stored transitions ``(s_t, a_t, s_{t+1})`` drawn without
    replacement; ``D_S`` / ``D_A``: ``num_samples`` draws from the stored states and
    actions. ``learned_reward`` maps observations ``[n, obs_dim]`` to ``[n]`` (e.g. the
    posterior-mean reward); it is applied to :func:`obs_from_state` of each state.
    """
    env_id = read_file_attrs(path).get("env_id")
    if env_id not in MUJOCO_SPECS:
        return None
    try:
        sim = load_sim_transitions(path)
    except ValueError:
        return None
    k_cov, k_marg = jax.random.split(key)
    n = min(int(num_coverage), sim.rows.size)
    idx = np.sort(np.asarray(jax.random.choice(k_cov, sim.rows.size, (n,), replace=False)))
    S, A = sample_marginals(k_marg, sim.states, sim.actions, int(num_samples))
    learned = state_reward(lambda x: learned_reward(obs_from_state(env_id, x)))
    return epic_distance(
        true_reward_fn(env_id), learned, sim.states[idx], sim.actions[idx], sim.next_states[idx], S, A, gamma=gamma
    )
