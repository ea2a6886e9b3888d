"""Offline RL on preference-learned rewards: transitions, the reward transform, IQL,
evaluation rollouts with normalised scores, and reward-quality measures (EPIC and
correlations).

Typical use (the caller jits once)::

    tr = load_transitions(path)
    rewards, t = transform_rewards(tr.rewards)            # GT; or learned / zeros
    data, mu, sd = iql.data_from_transitions(tr, rewards)
    cfg = iql.IQLConfig(num_steps=200_000, terminal_reward=t.floor)
    state = iql.init(key, tr.obs_dim, tr.act_dim, cfg, obs_mean=mu, obs_std=sd)
    run = jax.jit(iql.train, static_argnames=("num_steps", "config"))
    state, info = run(key, state, data, 50_000, cfg)
    act = jax.jit(iql.act)
    res = evaluate_policy(env_id, lambda o: act(iql.policy_of(state), o), 5, seed=0)

Many runs (reward sources × seeds) on one dataset train together in one vmapped program
with :func:`train_runs` (:mod:`.multirun`: lockstep evaluations, checkpoint, resume).
"""

from . import iql, multirun
from ..data.datasets.mujoco_rewards import (
    MUJOCO_SPECS,
    SimTransitions,
    epic_to_true_reward,
    load_sim_transitions,
    obs_from_state,
    sim_state,
    true_reward_fn,
)
from ..maths.evaluation.reward_metrics import (
    canonicalize,
    epic_distance,
    pearson,
    pearson_distance,
    reward_quality,
    sample_marginals,
    segment_returns,
    separable_reward,
    spearman,
    state_reward,
)
from .iql import IQLConfig, IQLData, IQLInfo, IQLState, Policy
from .multirun import KeySchedule, MultiRunResult, RunSpec, paired_schedule, run_schedule, train_runs
from .reference_scores import ReferenceScores, compute_reference_returns, env_id_of, reference_scores, sidecar_path
from .learned_reward import LearnedReward, RewardSourceError, load_reward
from .reward_transform import (
    REWARD_CLIP,
    RewardTransform,
    absorbing_rewards,
    apply_reward_transform,
    fit_reward_transform,
    transform_rewards,
)
from .rollouts import EvalResult, episode_seeds, evaluate_policy, normalized_score
from .transitions import Transitions, TransitionsError, load_transitions, read_file_attrs, transitions_from_arrays

__all__ = [
    "EvalResult",
    "LearnedReward",
    "RewardSourceError",
    "absorbing_rewards",
    "load_reward",
    "IQLConfig",
    "IQLData",
    "IQLInfo",
    "IQLState",
    "KeySchedule",
    "MUJOCO_SPECS",
    "MultiRunResult",
    "Policy",
    "REWARD_CLIP",
    "ReferenceScores",
    "RewardTransform",
    "RunSpec",
    "SimTransitions",
    "Transitions",
    "TransitionsError",
    "apply_reward_transform",
    "canonicalize",
    "compute_reference_returns",
    "env_id_of",
    "episode_seeds",
    "epic_distance",
    "epic_to_true_reward",
    "evaluate_policy",
    "fit_reward_transform",
    "iql",
    "load_sim_transitions",
    "load_transitions",
    "multirun",
    "normalized_score",
    "obs_from_state",
    "paired_schedule",
    "pearson",
    "pearson_distance",
    "read_file_attrs",
    "reference_scores",
    "reward_quality",
    "run_schedule",
    "sample_marginals",
    "segment_returns",
    "separable_reward",
    "sidecar_path",
    "sim_state",
    "spearman",
    "state_reward",
    "train_runs",
    "transform_rewards",
    "transitions_from_arrays",
    "true_reward_fn",
]
