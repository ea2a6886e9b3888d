"""Reward quality of a finished run, against the dataset's ground truth (``summary.json``
field ``reward_quality``).

The learned reward is the posterior mean ``r̄(s) = 1/M Σ_m r_θm(s)`` over ``M`` models
drawn once with a key of its own (so no metric of the run moves). On the **test pairs'
segments** (both slots of every test pair):

* ``reward_pearson``: Pearson correlation of ``r̄(s_t)`` with the true ``r_t`` over the
  states those segments cover;
* ``segment_return_pearson`` / ``segment_return_spearman``: correlations of the segments'
  learned and true returns ``Σ_t r̄(s_t)`` vs ``Σ_t r_t``;
* ``epic``: the EPIC distance (Gleave et al. 2021; :mod:`prefekf.maths.evaluation.reward_metrics`) between
  ``R(s, a, s') = r̄(s)`` and the true reward, where the true reward is a function of
  ``(s, a, s')``: the built-in MuJoCo tasks (and D4RL files naming a v5 env with stored
  ``infos/qpos`` / ``infos/qvel``), from the simulator state
  (:func:`prefekf.data.datasets.mujoco_rewards.epic_to_true_reward`: 10,000 coverage
  transitions, 256 state / action samples from the dataset), and the tasks whose reward is
  a known function of the observation: the synthetic task and the Maze2D tasks
  (:func:`prefekf.data.datasets.maze_layout.goal_rewards` of the task's ``reward``; the goal
  is part of the observation). None elsewhere.

Everything is None without ground-truth rewards (a dataset without rewards, SOAR's
success/failure labels).
"""

from __future__ import annotations

from typing import Any, Callable

import jax
import numpy as np

from ..data.datasets import TrajectoryDataset
from ..data.pairs import covered_rows
from ..maths.evaluation.reward_metrics import epic_distance, host_rng, pearson, sample_from_marginals, segment_returns, spearman, state_reward
from ..learning.task import Task

__all__ = ["QUALITY_KEYS", "run_reward_quality", "true_reward_epic"]

QUALITY_KEYS = ("epic", "reward_pearson", "segment_return_pearson", "segment_return_spearman")
_NUM_COVERAGE = 10_000
_NUM_SAMPLES = 256


def _none() -> dict[str, Any]:
    return {k: None for k in QUALITY_KEYS}


def _finite(x: float | None) -> float | None:
    return None if x is None or not np.isfinite(x) else float(x)


def _observation_reward(ds: TrajectoryDataset) -> Callable[[np.ndarray], np.ndarray] | None:
    """The true reward of ``ds`` as a function of its observations, where it is one."""
    if ds.kind == "synthetic":
        from ..data.datasets import synthetic_reward

        return synthetic_reward
    from ..data.datasets.maze_layout import REWARD_KINDS, goal_rewards, layout_of_metadata

    kind = ds.metadata.get("reward")
    if layout_of_metadata(ds.metadata) is not None and kind in REWARD_KINDS and ds.obs_dim == 6:
        return lambda obs: goal_rewards(obs, kind)
    return None


def _state_epic(key: jax.Array, true_fn: Callable[[np.ndarray], np.ndarray], reward: Callable[[np.ndarray], np.ndarray],
                ds: TrajectoryDataset, gamma: float) -> float:
    """EPIC between two rewards of the observation: coverage ``(s_t, s_{t+1})`` within
    trajectories, ``D_S`` the stored states (actions are unused by both)."""
    last = np.zeros(ds.num_states, bool)
    last[ds.starts + ds.lengths - 1] = True
    rows = np.flatnonzero(~last)
    rng = host_rng(key)
    idx = np.sort(rng.choice(rows, min(_NUM_COVERAGE, rows.size), replace=False))
    obs = ds.observations
    no_actions = np.zeros((obs.shape[0], 1), np.float32)
    S, A = sample_from_marginals(rng, obs, no_actions, _NUM_SAMPLES)
    return epic_distance(state_reward(true_fn), state_reward(reward), obs[idx], no_actions[idx], obs[idx + 1], S, A,
                         gamma=gamma)


def true_reward_epic(key: jax.Array, reward: Callable[[np.ndarray], np.ndarray], ds: TrajectoryDataset,
                     gamma: float = 0.99) -> float | None:
    """EPIC distance of a per-observation reward to the dataset's true reward, or None
    where the true reward cannot be evaluated (module docstring)."""
    true_fn = _observation_reward(ds)
    if true_fn is not None:
        return _state_epic(key, true_fn, reward, ds, gamma)
    path = ds.metadata.get("path")
    if not path:
        return None
    from ..data.datasets.mujoco_rewards import MUJOCO_SPECS, epic_to_true_reward

    env_id = ds.metadata.get("env_id") or (ds.metadata.get("attrs") or {}).get("env_id")
    if env_id not in MUJOCO_SPECS:
        return None
    return epic_to_true_reward(key, reward, path, gamma=gamma, num_coverage=_NUM_COVERAGE, num_samples=_NUM_SAMPLES,
                               env_id=str(env_id))


def run_reward_quality(key: jax.Array, reward: Callable[[np.ndarray], np.ndarray], ds: TrajectoryDataset,
                       task: Task) -> dict[str, Any]:
    """``{epic, reward_pearson, segment_return_pearson, segment_return_spearman}`` of a
    per-observation reward (raw observations ``[n, D] → [n]``) on ``task``'s test pairs
    (module docstring); NaN correlations (a constant reward) become None."""
    if ds.rewards is None or task.mode != "segments" or task.test.size == 0:
        return _none()
    test = task.test
    learned = np.zeros(ds.num_states, np.float64)
    rows = covered_rows(ds.num_states, [test])
    learned[rows] = reward(ds.observations[rows])
    starts = np.concatenate([test.a_start, test.b_start])
    lengths = np.concatenate([test.a_len, test.b_len])
    true = np.asarray(ds.rewards, np.float64)
    ret_l, ret_t = segment_returns(learned, starts, lengths), segment_returns(true, starts, lengths)
    out = {"reward_pearson": _finite(pearson(learned[rows], true[rows])),
           "segment_return_pearson": _finite(pearson(ret_l, ret_t)),
           "segment_return_spearman": _finite(spearman(ret_l, ret_t))}
    out["epic"] = _finite(true_reward_epic(key, reward, ds))
    return {k: out.get(k) for k in QUALITY_KEYS}
