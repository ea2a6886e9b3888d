"""The one reward transform applied before IQL, to ground-truth and learned rewards alike.

**Transform.** z-score over the dataset's transitions, clip, and — only on a dataset
with terminal states — shift so that the smallest transformed reward is 0::

    z  = clip((r − μ) / σ, −10, 10),      μ = mean_t r_t,  σ = std_t r_t,
    r' = z − min_t z_t    if the dataset has terminals,      r' = z    otherwise,

and ``r' = 0`` everywhere when ``σ`` is (numerically) zero, so the Zero reference and
any constant reward stay exactly zero. The z-score and the clip are the paper's
pipeline ("normalisation of reward … clipping for reward values exceeding 10", its
appendix on offline RL); the floor is ours, for terminations (below).

**Why a z-score and not scale-only.** A reward learned from Bradley–Terry preferences
over equal-length segments is identified only up to a positive scale and an additive
constant: adding ``c`` to every step adds ``L c`` to both segment returns and leaves
every preference probability unchanged, so the learned offset is whatever the prior or
initialisation left there. The transform is a canonical form of that equivalence class:
``T(a r + b) = T(r)`` for every ``a > 0`` and ``b`` (the z-score removes ``a`` and
``b``; the floor is computed from the z-scores). Hence a learned reward that recovers
the true one up to scale and shift — the best any preference learner can do — becomes
*identical* to the transformed ground truth, and the GT reference is exactly the policy
a perfect reward learner would reach. A scale-only normalisation (IQL's MuJoCo practice
``r · 1000 / (max return − min return)``, Kostrikov et al. 2021, or ``r / σ``) keeps
GT's own offset but leaves the learned reward's arbitrary one in place, so GT vs
learned would compare offsets, not reward quality.

**Terminations: why the floor.** Without terminals (``halfcheetah-mixed``: only
timeouts, which keep bootstrapping) a constant shift is harmless — ``Q`` and ``V`` move
by ``b / (1 − γ)``, advantages do not — so the plain z-score is used (centred targets
are also the easiest for the networks). With terminal states a shift is *not*
harmless: terminating contributes a future value of 0, so adding ``b`` to every reward
changes an episode of length ``L`` by ``b L`` and with it the incentive to survive.
After a plain z-score, terminating is worth as much as the dataset's *average* step
forever, and every below-average state becomes worse than falling. Measured on
``hopper-mixed`` (25K steps, one seed): standing still earns ``r ≈ 1.0``, ``z = −0.33``,
and z-scored GT IQL fell after ~144 steps (normalised score 36) while Zero IQL (close
to behaviour cloning) stood for the whole episode (100). The floor encodes the
convention of the locomotion tasks, whose terminals are failures (a fall): every
observed state is at least as good as terminating, as the true reward's alive bonus
makes it. A task whose terminals are *successes* (reaching a goal, e.g. AntMaze) needs
the opposite convention (IQL uses ``r − 1``); it is not among the built-in tasks.

**Clip.** ±10 standard deviations only touches outliers (a learned reward extrapolating
on rare states); it also bounds the floor shift by 10.

The statistics are those of the rewards being transformed (each reward source its own),
over every transition fed to IQL. Re-applying the transform to transformed rewards is
the identity unless values were clipped.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

__all__ = ["REWARD_CLIP", "RewardTransform", "fit_reward_transform", "apply_reward_transform", "transform_rewards"]

REWARD_CLIP = 10.0
_REL_TOL = 1e-8  # σ below this fraction of (1 + |μ|) counts as a constant reward


class RewardTransform(NamedTuple):
    """Fitted transform ``r' = clip((r − mean) / std, ±clip) + offset``.

    ``offset`` is ``−min z`` on a dataset with terminals, else 0; ``std == 0`` means
    "constant reward": every transformed value is 0.
    """

    mean: float
    std: float
    clip: float = REWARD_CLIP
    offset: float = 0.0


def _zscore(r: np.ndarray, mean: float, std: float, clip: float) -> np.ndarray:
    return np.clip((r - mean) / std, -clip, clip)


def fit_reward_transform(rewards: np.ndarray, *, has_terminals: bool, clip: float = REWARD_CLIP) -> RewardTransform:
    """Fit the transform to per-transition rewards ``[N]`` (float64 statistics).

    Args:
        rewards: the rewards of every transition fed to IQL.
        has_terminals: whether any of those transitions is terminal (``dones`` has a 1);
            it decides the floor (module docstring). Keyword-only and required, so the
            caller decides it from the data.
        clip: the clip in standard deviations.

    Raises:
        ValueError: empty or non-finite rewards, or a non-positive ``clip``.
    """
    r = np.asarray(rewards, dtype=np.float64).reshape(-1)
    if r.size == 0:
        raise ValueError("rewards: empty array, cannot fit the reward transform")
    if not np.all(np.isfinite(r)):
        raise ValueError(f"rewards: non-finite value at row {int(np.argwhere(~np.isfinite(r))[0, 0])}")
    if not clip > 0:
        raise ValueError(f"reward clip must be > 0, got {clip}")
    mean = float(r.mean())
    std = float(r.std())
    if std <= _REL_TOL * (1.0 + abs(mean)):
        return RewardTransform(mean=mean, std=0.0, clip=float(clip), offset=0.0)
    offset = -float(_zscore(r, mean, std, clip).min()) if has_terminals else 0.0
    return RewardTransform(mean=mean, std=std, clip=float(clip), offset=offset)


def apply_reward_transform(transform: RewardTransform, rewards: np.ndarray) -> np.ndarray:
    """``clip((r − mean) / std, ±clip) + offset`` as float32, same shape as ``rewards``."""
    r = np.asarray(rewards, dtype=np.float64)
    if transform.std == 0.0:
        return np.zeros(r.shape, dtype=np.float32)
    return (_zscore(r, transform.mean, transform.std, transform.clip) + transform.offset).astype(np.float32)


def transform_rewards(
    rewards: np.ndarray, *, has_terminals: bool, clip: float = REWARD_CLIP
) -> tuple[np.ndarray, RewardTransform]:
    """Fit on ``rewards`` and apply: returns ``(r' float32 [N], fitted transform)``."""
    t = fit_reward_transform(rewards, has_terminals=has_terminals, clip=clip)
    return apply_reward_transform(t, rewards), t
