"""Reward-quality measures: EPIC distance and per-transition / segment-return correlations
(used at the end of every run, :mod:`prefekf.experiments.runner`, and by offline RL).

**EPIC** (Gleave et al. 2021, "Quantifying differences in reward functions"). With
state and action samplers ``D_S``, ``D_A`` (here: marginals of the dataset), the
canonically shaped reward is (their Definition 4.1)::

    C(R)(s, a, s') = R(s, a, s') + E[γ R(s', A, S') − R(s, A, S') − γ R(S, A, S')],
    S, S' ~ D_S,  A ~ D_A  independent,

and the EPIC distance is the Pearson distance of the canonical rewards over a coverage
distribution of transitions ``(s, a, s')``::

    D_EPIC(R_a, R_b) = D_ρ(C(R_a), C(R_b)),   D_ρ(X, Y) = sqrt((1 − ρ(X, Y)) / 2).

**Estimator.** With ``M`` paired samples ``(A_j, S'_j)`` and the same ``M`` states as
``S_k``::

    m(x) = 1/M Σ_j R(x, A_j, S'_j),   c = 1/M Σ_k m(S_k),
    Ĉ(R)(s, a, s') = R(s, a, s') + γ m(s') − m(s) − γ c.

Both rewards use the *same* samples, which makes the closed forms exact rather than
Monte-Carlo approximate: ``Ĉ`` is linear in ``R``, so a positive rescaling gives
``ρ = 1`` (distance 0) and negation ``ρ = −1`` (distance 1); for a potential-shaped
``R' = R + γ Φ(s') − Φ(s)`` the shaping terms cancel up to the constant
``γ (mean_k Φ(S_k) − mean_j Φ(S'_j))``, which is 0 because ``S_k`` and ``S'_j`` are
the same states (and a constant would not move ``ρ`` anyway).

Reward callables take batches ``(s [n, Ds], a [n, Da], s' [n, Ds]) → [n]`` (NumPy or
JAX arrays; results are converted to float64 NumPy). For the built-in MuJoCo tasks the
"state" is the simulator state ``[qpos, qvel]`` (:mod:`.true_rewards`), so the true
reward — which needs the x position the observation lacks — is a function of it.
"""

from __future__ import annotations

from typing import Callable

import jax
import numpy as np
from jax import Array

__all__ = [
    "RewardFn",
    "canonicalize",
    "epic_distance",
    "pearson",
    "pearson_distance",
    "reward_quality",
    "host_rng",
    "sample_from_marginals",
    "sample_marginals",
    "segment_returns",
    "separable_reward",
    "spearman",
    "state_reward",
]

RewardFn = Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]


class _StateReward:
    """A reward of the state alone, ``R(s, a, s') = f(s)``, marked so that
    :func:`canonicalize` evaluates ``m(x) = f(x)`` directly instead of over ``M`` samples."""

    state_only = True

    def __init__(self, fn: Callable[[np.ndarray], np.ndarray]) -> None:
        self.fn = fn

    def __call__(self, s: np.ndarray, a: np.ndarray, s2: np.ndarray) -> np.ndarray:
        return self.fn(s)


def state_reward(fn: Callable[[np.ndarray], np.ndarray]) -> RewardFn:
    """Wrap ``f(s [n, Ds]) → [n]`` (e.g. a learned per-state reward) as ``R(s, a, s') = f(s)``.

    Its canonical form is ``γ (f(s') − mean_k f(S_k))``; :func:`canonicalize` computes it
    with ``N + M`` evaluations of ``f`` instead of ``(3N + M) M``.
    """
    return _StateReward(fn)


class _SeparableReward:
    """``R(s, a, s') = f(s) + g(a) + h(s')``, marked so that :func:`canonicalize` uses
    ``m(x) = f(x) + mean_j g(A_j) + mean_j h(S'_j)`` (exact: the mean over the samples of
    a sum of one-argument terms) instead of ``M`` reward calls per state."""

    def __init__(self, f: Callable[[np.ndarray], np.ndarray], g: Callable[[np.ndarray], np.ndarray],
                 h: Callable[[np.ndarray], np.ndarray]) -> None:
        self.f, self.g, self.h = f, g, h

    def __call__(self, s: np.ndarray, a: np.ndarray, s2: np.ndarray) -> np.ndarray:
        return np.asarray(self.f(s), np.float64) + np.asarray(self.g(a), np.float64) + np.asarray(self.h(s2), np.float64)


def separable_reward(f: Callable[[np.ndarray], np.ndarray], g: Callable[[np.ndarray], np.ndarray],
                     h: Callable[[np.ndarray], np.ndarray]) -> RewardFn:
    """Wrap ``R(s, a, s') = f(s) + g(a) + h(s')`` (each ``[n, ·] → [n]``), e.g. the MuJoCo
    rewards ``−x/dt − w‖a‖² + x'/dt + h·healthy(s')``; :func:`canonicalize` then needs
    ``O(N + M)`` evaluations instead of ``O(N M)``, with the same result."""
    return _SeparableReward(f, g, h)


def host_rng(key: Array) -> np.random.Generator:
    """A NumPy generator seeded from a JAX key's data: host-side sampling (indices into
    host arrays) without compiling a JAX program per call (an eager
    ``jax.random.choice`` costs ~1 s of compilation on a busy CPU)."""
    return np.random.default_rng(np.asarray(jax.random.key_data(key)).astype(np.uint64).ravel())


def sample_marginals(key: Array, states: np.ndarray, actions: np.ndarray, num_samples: int) -> tuple[np.ndarray, np.ndarray]:
    """Independent draws (with replacement) from the state and action marginals.

    ``states [N, Ds]``, ``actions [N, Da]`` → ``(S [M, Ds], A [M, Da])``; the row
    indices of ``S`` and ``A`` are drawn independently (:func:`host_rng` of ``key``), so
    the pairs are independent.
    """
    return sample_from_marginals(host_rng(key), states, actions, num_samples)


def sample_from_marginals(rng: np.random.Generator, states: np.ndarray, actions: np.ndarray,
                          num_samples: int) -> tuple[np.ndarray, np.ndarray]:
    """:func:`sample_marginals` with a NumPy generator."""
    i_s = rng.integers(0, states.shape[0], num_samples)
    i_a = rng.integers(0, actions.shape[0], num_samples)
    return np.asarray(states)[i_s], np.asarray(actions)[i_a]


def _mean_reward_over_samples(
    reward_fn: RewardFn, x: np.ndarray, action_samples: np.ndarray, state_samples: np.ndarray, max_rows: int
) -> np.ndarray:
    """``m(x_i) = 1/M Σ_j R(x_i, A_j, S'_j)``: ``x [n, Ds] → [n]`` in chunks of ≤ ``max_rows`` calls."""
    n, M = x.shape[0], state_samples.shape[0]
    per_chunk = max(1, max_rows // M)
    out = np.empty(n, dtype=np.float64)
    for lo in range(0, n, per_chunk):
        xi = x[lo : lo + per_chunk]
        c = xi.shape[0]
        s = np.repeat(xi, M, axis=0)
        a = np.tile(action_samples, (c, 1))
        s2 = np.tile(state_samples, (c, 1))
        r = np.asarray(reward_fn(s, a, s2), dtype=np.float64).reshape(c, M)
        out[lo : lo + c] = r.mean(axis=1)
    return out


def canonicalize(
    reward_fn: RewardFn,
    obs: np.ndarray,
    actions: np.ndarray,
    next_obs: np.ndarray,
    state_samples: np.ndarray,
    action_samples: np.ndarray,
    *,
    gamma: float = 0.99,
    max_rows: int = 1 << 20,
) -> np.ndarray:
    """Canonically shaped reward ``Ĉ(R)`` on coverage transitions (module docstring).

    Args:
        reward_fn: ``(s, a, s') → r`` on batches.
        obs, actions, next_obs: coverage transitions ``[N, Ds]``, ``[N, Da]``, ``[N, Ds]``.
        state_samples, action_samples: ``[M, Ds]``, ``[M, Da]`` from ``D_S``, ``D_A``.
        gamma: discount of the canonicalisation (that of the task).
        max_rows: most ``(s, a, s')`` rows per reward call.

    Returns:
        float64 ``[N]``.
    """
    S, A = np.asarray(state_samples), np.asarray(action_samples)
    if S.shape[0] != A.shape[0] or S.shape[0] == 0:
        raise ValueError(f"state_samples and action_samples need the same M > 0 rows, got {S.shape[0]} and {A.shape[0]}")
    N = obs.shape[0]
    if getattr(reward_fn, "state_only", False):  # r = m(s) = f(s) cancel: Ĉ = γ (f(s') − mean_k f(S_k)), N + M calls
        f = np.asarray(reward_fn.fn(np.concatenate([next_obs, S], axis=0)), dtype=np.float64).reshape(-1)  # type: ignore[attr-defined]
        return gamma * (f[:N] - f[N:].mean())
    pool = np.concatenate([obs, next_obs, S], axis=0)
    if isinstance(reward_fn, _SeparableReward):
        m = np.asarray(reward_fn.f(pool), np.float64).reshape(-1) + float(np.mean(reward_fn.g(A))) + float(np.mean(reward_fn.h(S)))
    else:
        m = _mean_reward_over_samples(reward_fn, pool, A, S, max_rows)
    m_s, m_next, c = m[:N], m[N : 2 * N], m[2 * N :].mean()
    r = np.asarray(reward_fn(obs, actions, next_obs), dtype=np.float64).reshape(N)
    return r + gamma * m_next - m_s - gamma * c


def pearson(x: np.ndarray, y: np.ndarray) -> float:
    """Pearson correlation of two ``[N]`` arrays (float64); NaN when either is constant."""
    x = np.asarray(x, dtype=np.float64).reshape(-1)
    y = np.asarray(y, dtype=np.float64).reshape(-1)
    if x.shape != y.shape or x.size < 2:
        raise ValueError(f"pearson needs two arrays of the same length >= 2, got {x.shape} and {y.shape}")
    xc, yc = x - x.mean(), y - y.mean()
    den = np.sqrt(np.dot(xc, xc) * np.dot(yc, yc))
    if den == 0.0:
        return float("nan")
    return float(np.clip(np.dot(xc, yc) / den, -1.0, 1.0))


def _ranks(x: np.ndarray) -> np.ndarray:
    """Ranks 1..N with ties sharing their average rank (``scipy.stats.rankdata`` 'average')."""
    order = np.argsort(x, kind="mergesort")
    xs = x[order]
    first = np.concatenate([[True], xs[1:] != xs[:-1]])
    group = np.cumsum(first) - 1
    starts = np.flatnonzero(first)
    ends = np.concatenate([starts[1:], [x.size]])
    avg = (starts + ends + 1) / 2.0  # mean of ranks starts+1 .. ends
    ranks = np.empty(x.size, dtype=np.float64)
    ranks[order] = avg[group]
    return ranks


def spearman(x: np.ndarray, y: np.ndarray) -> float:
    """Spearman rank correlation: Pearson of the average ranks."""
    x = np.asarray(x, dtype=np.float64).reshape(-1)
    y = np.asarray(y, dtype=np.float64).reshape(-1)
    if x.shape != y.shape:
        raise ValueError(f"spearman needs two arrays of the same length, got {x.shape} and {y.shape}")
    return pearson(_ranks(x), _ranks(y))


def pearson_distance(x: np.ndarray, y: np.ndarray) -> float:
    """``D_ρ = sqrt((1 − ρ) / 2)`` in [0, 1]; NaN when either array is constant."""
    rho = pearson(x, y)
    return float(np.sqrt(max(0.0, (1.0 - rho) / 2.0))) if np.isfinite(rho) else float("nan")


def epic_distance(
    reward_a: RewardFn,
    reward_b: RewardFn,
    obs: np.ndarray,
    actions: np.ndarray,
    next_obs: np.ndarray,
    state_samples: np.ndarray,
    action_samples: np.ndarray,
    *,
    gamma: float = 0.99,
    max_rows: int = 1 << 20,
) -> float:
    """EPIC distance in [0, 1] between two rewards (module docstring); arguments as in
    :func:`canonicalize`, the same samples for both rewards."""
    ca = canonicalize(reward_a, obs, actions, next_obs, state_samples, action_samples, gamma=gamma, max_rows=max_rows)
    cb = canonicalize(reward_b, obs, actions, next_obs, state_samples, action_samples, gamma=gamma, max_rows=max_rows)
    return pearson_distance(ca, cb)


def segment_returns(rewards: np.ndarray, starts: np.ndarray, lengths: np.ndarray | int) -> np.ndarray:
    """``Σ_{t = start}^{start + len − 1} r_t`` per segment: ``rewards [T]`` → float64 ``[n]``."""
    r = np.asarray(rewards, dtype=np.float64).reshape(-1)
    st = np.asarray(starts, dtype=np.int64).reshape(-1)
    ln = np.broadcast_to(np.asarray(lengths, dtype=np.int64), st.shape)
    if np.any(st < 0) or np.any(ln < 1) or np.any(st + ln > r.size):
        raise ValueError(f"segments fall outside the {r.size} rewards")
    csum = np.concatenate([[0.0], np.cumsum(r)])
    return csum[st + ln] - csum[st]


def reward_quality(
    learned: np.ndarray, true: np.ndarray, seg_starts: np.ndarray, seg_lengths: np.ndarray | int
) -> dict[str, float]:
    """Correlations of a learned with the true per-step reward ``[T]`` and of their
    segment returns over the given segments.

    Returns:
        ``{"reward_pearson", "segment_return_pearson", "segment_return_spearman"}``.
    """
    gl, gt = segment_returns(learned, seg_starts, seg_lengths), segment_returns(true, seg_starts, seg_lengths)
    return {
        "reward_pearson": pearson(learned, true),
        "segment_return_pearson": pearson(gl, gt),
        "segment_return_spearman": spearman(gl, gt),
    }
