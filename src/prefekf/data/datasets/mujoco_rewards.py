"""Ground-truth rewards of the MuJoCo v5 tasks as vectorised functions of ``(s, a, s')``,
the stored simulator-state transitions of a D4RL-schema file, and the EPIC distance of a
learned reward to the true one.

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

import json
import os
from typing import Callable, NamedTuple

import numpy as np
from jax import Array

from ...maths.evaluation.reward_metrics import RewardFn, epic_distance, host_rng, sample_from_marginals, separable_reward, state_reward
from .base import DatasetError
from .d4rl_hdf5 import METADATA_ATTR

__all__ = ["MUJOCO_SPECS", "MujocoRewardSpec", "SimTransitions", "env_id_of_file", "epic_rows_to_true_reward", "epic_to_true_reward", "load_sim_transitions",
           "obs_from_state", "sim_state", "true_reward_fn"]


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
    """``(s [n, nq+nv], a [n, A], s' [n, nq+nv]) → r [n]`` for a v5 task (module docstring).

    The reward is a sum of a term of ``s``, one of ``a`` and one of ``s'``
    (``−x/dt``, ``−w_c‖a‖²``, ``x'/dt + h·healthy(s')``), marked as such
    (:func:`prefekf.maths.evaluation.reward_metrics.separable_reward`) so that EPIC's canonicalisation
    takes ``O(N + M)`` evaluations instead of ``O(N M)``.
    """
    spec = _spec(env_id)

    def of_state(s: np.ndarray) -> np.ndarray:
        return -np.asarray(s, np.float64)[:, 0] / spec.dt

    def of_action(a: np.ndarray) -> np.ndarray:
        return -spec.ctrl_cost * np.sum(np.asarray(a, np.float64) ** 2, axis=-1)

    def of_next(s2: np.ndarray) -> np.ndarray:
        s2 = np.asarray(s2, np.float64)
        r = s2[:, 0] / spec.dt
        if spec.healthy_reward:
            r = r + spec.healthy_reward * _healthy(spec, s2)
        return r

    return separable_reward(of_state, of_action, of_next)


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
    env_id: str | None = None,
) -> float | None:
    """EPIC distance between a learned per-observation reward and the true reward of a
    D4RL-schema file that stores simulator states, or None where the true reward cannot
    be evaluated (no ``env_id`` with a closed form, no ``infos/qpos`` / ``infos/qvel``).

    Coverage: ``num_coverage`` stored transitions ``(s_t, a_t, s_{t+1})`` drawn without
    replacement; ``D_S`` / ``D_A``: ``num_samples`` draws from the stored states and
    actions. ``learned_reward`` maps observations ``[n, obs_dim]`` to ``[n]`` (e.g. the
    posterior-mean reward); it is applied to :func:`obs_from_state` of each state.
    ``env_id`` defaults to the one the file names (:func:`env_id_of_file`).
    """
    env_id = env_id_of_file(path) if env_id is None else env_id
    if env_id not in MUJOCO_SPECS:
        return None
    try:
        sim = load_sim_transitions(path)
    except (ValueError, OSError):
        return None
    rng = host_rng(key)
    n = min(int(num_coverage), sim.rows.size)
    idx = np.sort(rng.choice(sim.rows.size, n, replace=False))
    S, A = sample_from_marginals(rng, sim.states, sim.actions, int(num_samples))
    learned = state_reward(lambda x: learned_reward(obs_from_state(env_id, x)))
    return epic_distance(
        true_reward_fn(env_id), learned, sim.states[idx], sim.actions[idx], sim.next_states[idx], S, A, gamma=gamma
    )


def epic_rows_to_true_reward(
    key: Array,
    learned_rows: np.ndarray,
    path: str | os.PathLike[str],
    *,
    gamma: float = 0.99,
    num_coverage: int = 10_000,
    num_samples: int = 256,
    env_id: str | None = None,
) -> float | None:
    """:func:`epic_to_true_reward` for a learned reward known per stored step,
    ``learned_rows [T]`` (a reward of camera frames: every state EPIC evaluates is a
    stored step, whose frame the reward saw). The same draws as :func:`epic_to_true_reward`
    with the same key, so a state reward and a frame reward of the same steps are compared
    on the same transitions and samples."""
    env_id = env_id_of_file(path) if env_id is None else env_id
    if env_id not in MUJOCO_SPECS:
        return None
    try:
        sim = load_sim_transitions(path)
    except (ValueError, OSError):
        return None
    rng = host_rng(key)
    n = min(int(num_coverage), sim.rows.size)
    idx = np.sort(rng.choice(sim.rows.size, n, replace=False))
    # each state carries its row in a last column: the true reward drops it, the learned one reads it
    tagged = np.concatenate([sim.states, sim.rows[:, None].astype(np.float64)], axis=1)
    tagged_next = np.concatenate([sim.next_states, (sim.rows + 1)[:, None].astype(np.float64)], axis=1)
    S, A = sample_from_marginals(rng, tagged, sim.actions, int(num_samples))
    true = true_reward_fn(env_id)
    untagged = separable_reward(lambda s: true.f(s[:, :-1]), true.g, lambda s2: true.h(s2[:, :-1]))
    rows = np.asarray(learned_rows, np.float64)
    learned = state_reward(lambda x: rows[x[:, -1].astype(np.int64)])
    return epic_distance(untagged, learned, tagged[idx], sim.actions[idx], tagged_next[idx], S, A, gamma=gamma)


class SimTransitions(NamedTuple):
    """Transitions between stored simulator states (``infos/qpos``, ``infos/qvel``).

    Fields: states / next_states float64 ``[n, nq + nv]`` (``[qpos, qvel]`` before step
    ``t`` and before step ``t + 1``), actions float32 ``[n, act_dim]``, rows int64 ``[n]``
    (the file's step index ``t``, to look up per-step rewards).
    """

    states: np.ndarray
    actions: np.ndarray
    next_states: np.ndarray
    rows: np.ndarray


def load_sim_transitions(path: str | os.PathLike[str]) -> SimTransitions:
    """Steps ``t`` whose successor ``t + 1`` is stored in the same episode.

    The file stores the simulator state *before* each step, so the last step of every
    episode (a fall, a timeout) has no successor state and is left out.

    Raises:
        DatasetError: the file lacks ``infos/qpos`` / ``infos/qvel`` or ``actions``.
    """
    import h5py

    where = str(path)
    with h5py.File(path, "r") as f:
        for k in ("infos/qpos", "infos/qvel", "actions", "terminals"):
            if k not in f:
                raise DatasetError(f"{where}: missing field '{k}' (needed for simulator-state transitions)")
        qpos, qvel = np.asarray(f["infos/qpos"][()], np.float64), np.asarray(f["infos/qvel"][()], np.float64)
        acts = np.asarray(f["actions"][()], np.float32)
        ends = np.asarray(f["terminals"][()]).reshape(-1) != 0
        if "timeouts" in f:
            ends |= np.asarray(f["timeouts"][()]).reshape(-1) != 0
    T = qpos.shape[0]
    if qvel.shape[0] != T or acts.shape[0] != T or ends.shape[0] != T:
        raise DatasetError(f"{where}: fields 'infos/qpos', 'infos/qvel', 'actions', 'terminals' differ in rows")
    states = np.concatenate([qpos, qvel], axis=1)
    rows = np.flatnonzero(~ends[:-1])
    return SimTransitions(states[rows], acts.reshape(T, -1)[rows], states[rows + 1], rows.astype(np.int64))


def env_id_of_file(path: str | os.PathLike[str]) -> str | None:
    """The gymnasium id a D4RL-schema file names: its ``env_id`` attribute, else the
    ``env_id`` of its prefekf metadata (generated files), else None."""
    import h5py

    with h5py.File(path, "r") as f:
        attrs = dict(f.attrs.items())
    v = attrs.get("env_id")
    if v is None and METADATA_ATTR in attrs:
        try:
            v = json.loads(attrs[METADATA_ATTR]).get("env_id")
        except (TypeError, ValueError, AttributeError):
            v = None
    if isinstance(v, bytes):
        v = v.decode("utf-8", errors="replace")
    return str(v) if v else None
