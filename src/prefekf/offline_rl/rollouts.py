"""Policy evaluation in the dataset's gymnasium environment, and normalised scores.

``E`` environments run in lockstep: at every step the observations of all ``E``
episodes go through **one** batched policy call (so a jitted policy compiles once for
shape ``[E, obs_dim]``); finished episodes keep their last observation and their
actions are ignored. Episode ``i`` is reset with its own seed from
``np.random.SeedSequence(seed)``, so the same ``seed`` and policy give the same returns.

Normalised score (D4RL's convention): ``100 (R − R_random) / (R_best − R_random)``.
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import numpy as np

from ..data.datasets.mujoco_recipe import mujoco_warnings_to_log

__all__ = ["EvalResult", "episode_seeds", "evaluate_policy", "normalized_score"]

PolicyFn = Callable[[np.ndarray], np.ndarray]


class EvalResult(NamedTuple):
    """Per-episode undiscounted returns float64 ``[E]`` and lengths int64 ``[E]``."""

    returns: np.ndarray
    lengths: np.ndarray


def episode_seeds(seed: int, num_episodes: int) -> np.ndarray:
    """Reset seeds of the ``num_episodes`` episodes, int64 ``[E]`` in [0, 2³¹)."""
    state = np.random.SeedSequence(int(seed)).generate_state(int(num_episodes), dtype=np.uint32)
    return (state.astype(np.int64) & 0x7FFFFFFF).astype(np.int64)


def evaluate_policy(
    env_id: str,
    policy_fn: PolicyFn,
    num_episodes: int = 5,
    *,
    seed: int = 0,
    max_episode_steps: int = 1000,
    reset_seeds: np.ndarray | None = None,
) -> EvalResult:
    """Run ``num_episodes`` episodes of a deterministic policy in lockstep.

    Args:
        env_id: gymnasium id, e.g. ``"HalfCheetah-v5"``.
        policy_fn: ``obs float32 [E, obs_dim] → actions [E, act_dim]`` (e.g. a jitted
            ``functools.partial(iql.act, policy)``); called once per step.
        num_episodes: ``E``.
        seed: seeds the episodes' resets (:func:`episode_seeds`).
        max_episode_steps: time limit of each episode.
        reset_seeds: int ``[E]`` reset seeds that replace :func:`episode_seeds`
            (e.g. the same seeds tiled over several policies evaluated in lockstep).

    Returns:
        :class:`EvalResult` with the returns and lengths.
    """
    import gymnasium as gym

    if num_episodes < 1:
        raise ValueError(f"num_episodes must be >= 1, got {num_episodes}")
    with mujoco_warnings_to_log():
        try:
            envs = [gym.make(env_id, max_episode_steps=int(max_episode_steps), disable_env_checker=True) for _ in range(num_episodes)]
        except gym.error.Error as exc:
            raise ValueError(f"env_id {env_id!r}: cannot make the environment ({exc})") from exc
    returns = np.zeros(num_episodes, dtype=np.float64)
    lengths = np.zeros(num_episodes, dtype=np.int64)
    try:
        with mujoco_warnings_to_log():
            low, high = envs[0].action_space.low, envs[0].action_space.high
            seeds = episode_seeds(seed, num_episodes) if reset_seeds is None else np.asarray(reset_seeds).reshape(-1)
            if seeds.shape != (num_episodes,):
                raise ValueError(f"reset_seeds has {seeds.size} entries, expected {num_episodes}")
            obs = np.stack([env.reset(seed=int(s))[0] for env, s in zip(envs, seeds)])
            obs = obs.astype(np.float32)
            active = np.ones(num_episodes, dtype=bool)
            while active.any():
                actions = np.asarray(policy_fn(obs), dtype=np.float32)
                if actions.shape[0] != num_episodes:
                    raise ValueError(f"policy_fn returned {actions.shape[0]} actions for {num_episodes} observations")
                actions = np.clip(actions, low, high)
                for i in np.flatnonzero(active):
                    o, r, term, trunc, _ = envs[i].step(actions[i])
                    obs[i] = o
                    returns[i] += float(r)
                    lengths[i] += 1
                    if term or trunc:
                        active[i] = False
    finally:
        for env in envs:
            env.close()
    return EvalResult(returns=returns, lengths=lengths)


def normalized_score(returns: np.ndarray | float, r_random: float | None, r_best: float | None) -> np.ndarray | None:
    """``100 (R − R_random) / (R_best − R_random)`` elementwise; None without references.

    Raises:
        ValueError: ``R_best == R_random`` (no scale).
    """
    if r_random is None or r_best is None:
        return None
    if r_best == r_random:
        raise ValueError(f"reference scores are equal (R_random = R_best = {r_random}); no normalised score")
    return 100.0 * (np.asarray(returns, dtype=np.float64) - r_random) / (r_best - r_random)
