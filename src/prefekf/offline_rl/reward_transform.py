"""The one reward transform applied before IQL, to ground-truth and learned rewards alike.

**Transform.** z-score over the dataset's transitions, then clip::

    r' = clip((r − μ) / σ, −10, 10),     μ = mean_t r_t,  σ = std_t r_t,

and ``r' = 0`` everywhere when ``σ`` is (numerically) zero, so the Zero reference and
any constant reward stay exactly zero. This is the paper's pipeline ("normalisation of
reward … clipping for reward values exceeding 10", its appendix on offline RL).

**Why z-score and not scale-only.** A reward learned from Bradley–Terry preferences
over equal-length segments is identified only up to a positive scale and an additive
constant: adding ``c`` to every step adds ``L c`` to both segment returns and leaves
every preference probability unchanged, so the learned offset is whatever the prior or
initialisation left there. The z-score is a canonical form of that equivalence class:
``z(a r + b) = z(r)`` for every ``a > 0`` and ``b``. Hence a learned reward that recovers
the true one up to scale and shift — the best any preference learner can do — becomes
*identical* to the transformed ground truth, and the GT reference is exactly the policy
a perfect reward learner would reach. A scale-only normalisation (e.g. IQL's MuJoCo
practice ``r · 1000 / (max return − min return)``, Kostrikov et al. 2021, or
``r / σ``) keeps GT's own offset but leaves the learned reward's arbitrary one in
place, so GT vs learned would compare offsets, not reward quality.

**Terminations.** With terminal states (Hopper and Walker2d falling) a constant shift
is not harmless: terminating contributes a future value of 0, so shifting every reward
by ``b`` changes the return of an episode of length ``L`` by ``b L`` and with it the
incentive to survive. After the z-score, terminating is worth as much as staying at
the dataset's *average* per-step reward forever; GT's alive bonus (Hopper's +1 per
step) is absorbed into ``μ``. The z-scored GT reference therefore measures "ground
truth up to the preference equivalence", which is what the learned rewards are
compared with; it may differ from IQL on the raw GT reward on tasks with terminals.
Without terminals (``halfcheetah-mixed``: only timeouts, which keep bootstrapping) the
affine map is harmless: ``Q' = (Q − μ / (1 − γ)) / σ`` for every policy, expectiles
are affine-equivariant, and the advantages are divided by ``σ`` — IQL on ``r'`` is IQL
on ``r`` with temperature ``β / σ`` (the usual reason to normalise before fixing β).

**Clip.** ±10 standard deviations only touches outliers (a learned reward extrapolating
on rare states); it bounds the TD targets at ``10 / (1 − γ)``.

The statistics are those of the rewards being transformed (each reward source its own),
over every transition fed to IQL. Re-applying the transform to already transformed
rewards is the identity unless values were clipped.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

__all__ = ["REWARD_CLIP", "RewardTransform", "fit_reward_transform", "apply_reward_transform", "transform_rewards"]

REWARD_CLIP = 10.0
_REL_TOL = 1e-8  # σ below this fraction of (1 + |μ|) counts as a constant reward


class RewardTransform(NamedTuple):
    """Fitted z-score-and-clip transform ``r' = clip((r − mean) / std, ±clip)``.

    ``std == 0`` means "constant reward": every transformed value is 0.
    """

    mean: float
    std: float
    clip: float = REWARD_CLIP


def fit_reward_transform(rewards: np.ndarray, *, clip: float = REWARD_CLIP) -> RewardTransform:
    """Fit the transform to per-transition rewards ``[N]`` (float64 statistics).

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
        std = 0.0
    return RewardTransform(mean=mean, std=std, clip=float(clip))


def apply_reward_transform(transform: RewardTransform, rewards: np.ndarray) -> np.ndarray:
    """``clip((r − mean) / std, ±clip)`` as float32, same shape as ``rewards``."""
    r = np.asarray(rewards, dtype=np.float64)
    if transform.std == 0.0:
        return np.zeros(r.shape, dtype=np.float32)
    z = (r - transform.mean) / transform.std
    return np.clip(z, -transform.clip, transform.clip).astype(np.float32)


def transform_rewards(rewards: np.ndarray, *, clip: float = REWARD_CLIP) -> tuple[np.ndarray, RewardTransform]:
    """Fit on ``rewards`` and apply: returns ``(r' float32 [N], fitted transform)``."""
    t = fit_reward_transform(rewards, clip=clip)
    return apply_reward_transform(t, rewards), t
