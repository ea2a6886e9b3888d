"""A tiny fully synthetic task with a known reward function.

States follow smooth random walks with a per-trajectory drift, so that different
trajectories visit regions of different reward (quality differs across trajectories).
For trajectory ``i`` with ``L = length`` steps and ``dt = 1 / L``::

    s_0      ~ N(0, 0.5^2 I)
    d_i      = speed_i * u_i,  u_i uniform on the unit sphere, speed_i ~ U(0, 3)
    v_0      = d_i
    v_t      = 0.9 v_{t-1} + 0.1 d_i + 0.5 * eps_t,   eps_t ~ N(0, I)
    s_t      = s_{t-1} + dt * v_t                     (t = 1 .. L-1)

so each trajectory moves about ``speed_i`` units in total along its drift direction.
The known reward of a state ``s`` (see :func:`synthetic_reward`) is::

    r(s) = tanh(s @ w) + 0.5 * s[0],   w_k = (-1)^k / sqrt(k + 1)  (k = 0 .. obs_dim-1)

``actions`` (only written when the dataset is exported to a file) are the state
increments ``s_{t+1} - s_t``.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from .base import DatasetError, TrajectoryDataset

__all__ = ["make_synthetic", "synthetic_reward", "synthetic_weights"]


def synthetic_weights(obs_dim: int) -> np.ndarray:
    """The fixed weight vector ``w`` of the synthetic reward, float64 ``[obs_dim]``."""
    k = np.arange(obs_dim, dtype=np.float64)
    return (-1.0) ** k / np.sqrt(k + 1.0)


def synthetic_reward(states: np.ndarray) -> np.ndarray:
    """Ground-truth synthetic reward ``tanh(s @ w) + 0.5 * s[..., 0]``.

    Args:
        states: ``[..., obs_dim]`` array of states.

    Returns:
        float32 ``[...]`` rewards.
    """
    s = np.asarray(states, dtype=np.float64)
    if s.ndim < 1 or s.shape[-1] < 1:
        raise ValueError(f"states must have shape [..., obs_dim] with obs_dim >= 1, got {s.shape}")
    w = synthetic_weights(s.shape[-1])
    return (np.tanh(s @ w) + 0.5 * s[..., 0]).astype(np.float32)


def _synthetic_arrays(
    seed: int, num_trajectories: int, length: int, obs_dim: int
) -> tuple[np.ndarray, np.ndarray]:
    """States ``[N, L, D]`` and actions (increments) ``[N, L, D]``, float64."""
    rng = np.random.default_rng(seed)
    N, L, D = num_trajectories, length, obs_dim
    dt = 1.0 / L
    u = rng.standard_normal((N, D))
    u /= np.linalg.norm(u, axis=1, keepdims=True) + 1e-12
    drift = u * rng.uniform(0.0, 3.0, size=(N, 1))
    s = np.empty((N, L + 1, D))
    s[:, 0] = 0.5 * rng.standard_normal((N, D))
    v = drift.copy()
    eps = rng.standard_normal((N, L, D))
    for t in range(1, L + 1):
        v = 0.9 * v + 0.1 * drift + 0.5 * eps[:, t - 1]
        s[:, t] = s[:, t - 1] + dt * v
    return s[:, :L], np.diff(s, axis=1)


def make_synthetic(
    seed: int = 0, num_trajectories: int = 60, length: int = 100, obs_dim: int = 4
) -> TrajectoryDataset:
    """Build the synthetic dataset (deterministic for a given ``seed``).

    Args:
        seed: seed of the local ``np.random.default_rng`` (no global state is used).
        num_trajectories: number of trajectories ``N``.
        length: steps per trajectory ``L`` (all equal).
        obs_dim: state dimension ``D``.

    Returns:
        A :class:`TrajectoryDataset` with ``kind="synthetic"``, ``source="builtin:synthetic"``,
        observations float32 ``[N * L, D]`` and rewards ``synthetic_reward(observations)``.
    """
    if num_trajectories < 1 or length < 1 or obs_dim < 1:
        raise DatasetError(
            f"builtin:synthetic: num_trajectories, length and obs_dim must be >= 1 "
            f"(got {num_trajectories}, {length}, {obs_dim})"
        )
    states, _ = _synthetic_arrays(seed, num_trajectories, length, obs_dim)
    obs = states.reshape(-1, obs_dim).astype(np.float32)
    rewards = synthetic_reward(obs)
    starts = np.arange(num_trajectories, dtype=np.int64) * length
    lengths = np.full(num_trajectories, length, dtype=np.int64)
    md: dict[str, Any] = {
        "seed": int(seed),
        "num_trajectories": int(num_trajectories),
        "length": int(length),
        "obs_dim": int(obs_dim),
        "reward": "tanh(s @ w) + 0.5 * s[0], w_k = (-1)^k / sqrt(k + 1)",
        "w": synthetic_weights(obs_dim).tolist(),
    }
    return TrajectoryDataset(
        name="synthetic",
        observations=obs,
        rewards=rewards,
        starts=starts,
        lengths=lengths,
        success=None,
        kind="synthetic",
        source="builtin:synthetic",
        metadata=md,
    )
