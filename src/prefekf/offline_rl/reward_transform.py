"""The one reward transform applied before IQL, to ground-truth and learned rewards alike.

**Transform.** z-score over the dataset's transitions, then clip::

    r' = clip((r − μ) / σ, −10, 10),      μ = mean_t r_t,  σ = std_t r_t,

and ``r' = 0`` everywhere when ``σ`` is (numerically) zero, so the Zero reference and
any constant reward stay exactly zero. This is the paper's pipeline ("normalisation of
reward … clipping for reward values exceeding 10", its appendix on offline RL). The
fitted transform also reports the **floor** ``min_t r'_t``, which sets the value of
terminating (below).

**Why a z-score and not scale-only.** A reward learned from Bradley–Terry preferences
over equal-length segments is identified only up to a positive scale and an additive
constant: adding ``c`` to every step adds ``L c`` to both segment returns and leaves
every preference probability unchanged, so the learned offset is whatever the prior or
initialisation left there. The z-score is a canonical form of that equivalence class:
``z(a r + b) = z(r)`` for every ``a > 0`` and ``b``. Hence a learned reward that
recovers the true one up to scale and shift — the best any preference learner can do —
becomes *identical* to the transformed ground truth, and the GT reference is exactly the
policy a perfect reward learner would reach. A scale-only normalisation (IQL's MuJoCo
practice ``r · 1000 / (max return − min return)``, Kostrikov et al. 2021, or ``r / σ``)
keeps GT's own offset but leaves the learned reward's arbitrary one in place, so GT vs
learned would compare offsets, not reward quality.

**Terminations.** Without terminals (``halfcheetah-mixed``: only timeouts, which keep
bootstrapping) a constant shift is harmless: ``Q`` and ``V`` move by ``b / (1 − γ)``,
expectiles are affine-equivariant, advantages do not move (and the scale ``1/σ`` is a
temperature ``β / σ`` on the raw reward). With terminal states it is *not* harmless:
under the usual convention a terminal step's target is ``r`` alone (future value 0),
so shifting every reward by ``b`` changes an episode of length ``L`` by ``b L`` and with
it the incentive to survive. After the z-score, terminating would be worth the
dataset's *average* step forever, and every below-average state worse than falling: on
``hopper-mixed`` standing still earns ``r ≈ 1.0``, ``z = −0.33``. The locomotion tasks'
terminals are failures (a fall), and their true reward's alive bonus makes every
observed state better than falling; the pipeline keeps that meaning by letting a
terminal bootstrap from an absorbing state whose per-step reward is the floor,
``IQLConfig(terminal_reward=floor)`` (target ``r + γ floor / (1 − γ)``). That is the
same MDP as shifting every reward by ``−floor`` (all rewards ≥ 0, terminal value 0) up
to a constant, so it is invariant to the learned offset too, while the targets stay
centred. A task whose terminals are *successes* (reaching a goal, e.g. AntMaze) would
need the opposite convention; it is not among the built-in tasks.

**Clip.** ±10 standard deviations only touches outliers (a learned reward extrapolating
on rare states); it bounds the TD targets and the floor.

The statistics are those of the rewards being transformed (each reward source its own),
over every transition fed to IQL. Re-applying the transform to transformed rewards is
the identity unless values were clipped.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

__all__ = ["REWARD_CLIP", "RewardTransform", "absorbing_rewards", "fit_reward_transform", "apply_reward_transform",
           "transform_rewards"]

REWARD_CLIP = 10.0
_REL_TOL = 1e-8  # σ below this fraction of (1 + |μ|) counts as a constant reward


class RewardTransform(NamedTuple):
    """Fitted transform ``r' = clip((r − mean) / std, ±clip)`` and its ``floor = min r'``
    over the fitted rewards (the absorbing-state reward for terminals, module docstring).

    ``std == 0`` means "constant reward": every transformed value (and the floor) is 0.
    """

    mean: float
    std: float
    clip: float = REWARD_CLIP
    floor: float = 0.0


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
        return RewardTransform(mean=mean, std=0.0, clip=float(clip), floor=0.0)
    floor = float(np.clip((r - mean) / std, -clip, clip).min())
    return RewardTransform(mean=mean, std=std, clip=float(clip), floor=floor)


def apply_reward_transform(transform: RewardTransform, rewards: np.ndarray) -> np.ndarray:
    """``clip((r − mean) / std, ±clip)`` as float32, same shape as ``rewards``."""
    r = np.asarray(rewards, dtype=np.float64)
    if transform.std == 0.0:
        return np.zeros(r.shape, dtype=np.float32)
    return np.clip((r - transform.mean) / transform.std, -transform.clip, transform.clip).astype(np.float32)


def transform_rewards(rewards: np.ndarray, *, clip: float = REWARD_CLIP) -> tuple[np.ndarray, RewardTransform]:
    """Fit on ``rewards`` and apply: returns ``(r' float32 [N], fitted transform)``."""
    t = fit_reward_transform(rewards, clip=clip)
    return apply_reward_transform(t, rewards), t


def absorbing_rewards(rewards: np.ndarray, dones: np.ndarray, floor: float, discount: float) -> np.ndarray:
    """Fold the absorbing state's value into the terminal rows' rewards::

        r̃_t = r_t + d_t γ ρ / (1 − γ),

    so that IQL with ``terminal_reward = 0`` has exactly the targets of IQL with
    ``terminal_reward = ρ`` (:func:`prefekf.offline_rl.iql._td_target`:
    ``y = r + γ [(1 − d) V(s') + d ρ / (1 − γ)]``). Runs that differ in ``ρ`` (one per
    reward source) can then share one compiled, vmapped program. ``[N] → float32 [N]``.
    """
    r = np.asarray(rewards, np.float64)
    d = np.asarray(dones, np.float64)
    return (r + d * discount * float(floor) / (1.0 - discount)).astype(np.float32)
