"""Segments, query pools, the disjoint test set, warm-up pairs and feature normalisation.

A query is a pair of segments, each given by (start, length) into the dataset's
concatenated state array. Segments never cross a trajectory boundary.

Two ways to hold out the test set (``RunConfig.test_split``); in both the test pairs are
disjoint from the pool and warm-up pairs, and the feature-normalisation statistics come
from training states alone:

- ``"pairs"`` (default, the paper's protocol: "a held-out set of test queries"): pool,
  warm-up and test pairs are drawn from the same trajectories as distinct pairs; the
  statistics use only the states that some pool or warm-up segment covers.
- ``"trajectories"`` (stricter): a random fraction of the trajectories is held out; pool
  and warm-up pairs use only training trajectories, test pairs only held-out ones, and
  the statistics use training-trajectory states. This measures generalisation to unseen
  trajectories; on SOAR it leaves a small test set (e.g. 32 × 32 pairs for eggplant).

Two query modes:

- ``"segments"`` (dense rewards): segments of a fixed length L (default 50) at uniformly
  random valid start positions; pairs are distinct (unordered) within a set.
- ``"success_failure"`` (SOAR): whole trajectories, one success and one failure per pair;
  which slot holds the success is randomised per pair, so no model or metric can read the
  label from the slot; the oracle (:mod:`prefekf.data.oracles`) labels the pairs.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from .datasets.base import TrajectoryDataset
from .features import input_features

__all__ = [
    "QueryError",
    "QuerySet",
    "Normalizer",
    "SplitData",
    "split_trajectories",
    "fit_normalizer",
    "NORMALIZATIONS",
    "fit_normalizer_rows",
    "covered_rows",
    "valid_segment_starts",
    "sample_segment_pairs",
    "sample_success_failure_pairs",
    "max_distinct_pairs",
    "gather_segments",
    "touched_states",
    "DEFAULT_POOL_SIZE",
    "DEFAULT_TEST_SIZE",
    "TEST_SPLITS",
]

DEFAULT_POOL_SIZE = 150_000
DEFAULT_TEST_SIZE = 3_000
#: How the test set is held out (see the module docstring).
TEST_SPLITS = ("pairs", "trajectories")


class QueryError(ValueError):
    """The dataset cannot provide the requested queries; the message names the field."""


class QuerySet(NamedTuple):
    """``n`` pairs of segments: int64 arrays ``[n]`` of starts and lengths for slots a and b.

    ``a_traj``/``b_traj`` give the trajectory index of each slot (for bookkeeping).
    """

    a_start: np.ndarray
    a_len: np.ndarray
    b_start: np.ndarray
    b_len: np.ndarray
    a_traj: np.ndarray
    b_traj: np.ndarray

    @property
    def size(self) -> int:
        return int(self.a_start.shape[0])

    def take(self, idx: np.ndarray) -> "QuerySet":
        return QuerySet(*(f[idx] for f in self))

    def swap(self, flip: np.ndarray) -> "QuerySet":
        """Swap slots a and b where ``flip`` (bool ``[n]``) is True."""
        a = (self.a_start, self.a_len, self.a_traj)
        b = (self.b_start, self.b_len, self.b_traj)
        na = [np.where(flip, y, x) for x, y in zip(a, b)]
        nb = [np.where(flip, x, y) for x, y in zip(a, b)]
        return QuerySet(na[0], na[1], nb[0], nb[1], na[2], nb[2])

    @staticmethod
    def concatenate(sets: list["QuerySet"]) -> "QuerySet":
        return QuerySet(*(np.concatenate(fs) for fs in zip(*sets)))


@dataclass(frozen=True)
class Normalizer:
    """The reward model's input from raw observations: the input features
    (:mod:`prefekf.data.features`; ``observation``: the observation itself) normalised
    feature-wise with statistics fitted on training states, x̃ = (f(x) − mean) / std, and
    with ``clip`` set, x̃ clipped to [−clip, clip] (robust to rare outlying states: early
    falls in walker2d-mixed reach 29σ; see :data:`NORMALIZATIONS`)."""

    mean: np.ndarray           # [F] (F = D for the observation itself)
    std: np.ndarray            # [F]
    clip: float | None = None  # bound on |x̃|; None: plain z-score
    features: str = "observation"  # a concrete feature map of prefekf.data.features

    def __call__(self, x: np.ndarray) -> np.ndarray:
        out = (input_features(self.features, x) - self.mean) / self.std
        if self.clip is not None:
            out = np.clip(out, -self.clip, self.clip)
        return out.astype(np.float32)


#: Input normalisations (``task.normalize``): ``zscore`` (default) or ``clip`` (the z-score
#: clipped at ±``task.normalize_clip``).
NORMALIZATIONS = ("zscore", "clip")


class SplitData(NamedTuple):
    train_traj: np.ndarray  # int64 trajectory indices
    test_traj: np.ndarray


def split_trajectories(dataset: TrajectoryDataset, test_fraction: float, rng: np.random.Generator) -> SplitData:
    """Random trajectory-level split. SOAR splits success and failure separately so both
    sides keep both outcomes."""
    if not 0.0 < test_fraction < 1.0:
        raise QueryError(f"test_fraction must be in (0, 1), got {test_fraction}")
    groups = [np.arange(dataset.num_trajectories)]
    if dataset.success is not None:
        groups = [np.flatnonzero(dataset.success), np.flatnonzero(~dataset.success)]
    train, test = [], []
    for g in groups:
        if g.size < 2:
            raise QueryError(
                f"{dataset.source or dataset.name}: need at least 2 trajectories per group to split train/test, got {g.size}"
            )
        perm = rng.permutation(g)
        n_test = min(max(1, int(round(test_fraction * g.size))), g.size - 1)
        test.append(perm[:n_test])
        train.append(perm[n_test:])
    return SplitData(np.sort(np.concatenate(train)), np.sort(np.concatenate(test)))


def fit_normalizer(dataset: TrajectoryDataset, traj_idx: np.ndarray, eps: float = 1e-6, *, clip: float | None = None,
                   features: str = "observation") -> Normalizer:
    """Mean/std over the states of the given (training) trajectories only (``clip``,
    ``features``: see :class:`Normalizer`)."""
    rows = np.concatenate([np.arange(s, s + n) for s, n in zip(dataset.starts[traj_idx], dataset.lengths[traj_idx])])
    return fit_normalizer_rows(dataset.observations, rows, eps, clip=clip, features=features)


def covered_rows(num_states: int, sets: list["QuerySet"]) -> np.ndarray:
    """Sorted global indices of the states that at least one segment of ``sets`` covers."""
    diff = np.zeros(num_states + 1, np.int64)
    for q in sets:
        for st, ln in ((q.a_start, q.a_len), (q.b_start, q.b_len)):
            np.add.at(diff, st, 1)
            np.add.at(diff, st + ln, -1)
    return np.flatnonzero(np.cumsum(diff[:-1]) > 0)


def fit_normalizer_rows(observations: np.ndarray, rows: np.ndarray, eps: float = 1e-6, *, clip: float | None = None,
                        features: str = "observation") -> Normalizer:
    """Mean/std of the ``features`` of ``observations[rows]`` (the training states);
    ``clip`` bounds |x̃|."""
    if rows.size == 0:
        raise QueryError("no training states to fit the feature normalisation on")
    x = input_features(features, observations[rows]).astype(np.float64)
    mean = x.mean(axis=0)
    std = x.std(axis=0)
    std = np.where(std < eps, 1.0, std)  # constant features: centre only
    return Normalizer(mean.astype(np.float32), std.astype(np.float32), None if clip is None else float(clip), features)


def valid_segment_starts(dataset: TrajectoryDataset, traj_idx: np.ndarray, length: int) -> tuple[np.ndarray, np.ndarray]:
    """All global start indices of length-``length`` segments inside the given trajectories,
    with the trajectory each belongs to."""
    starts, trajs = [], []
    for t in traj_idx:
        n = int(dataset.lengths[t]) - length + 1
        if n > 0:
            starts.append(int(dataset.starts[t]) + np.arange(n))
            trajs.append(np.full(n, t))
    if not starts:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    return np.concatenate(starts).astype(np.int64), np.concatenate(trajs).astype(np.int64)


def max_distinct_pairs(num_items: int) -> int:
    return num_items * (num_items - 1) // 2


def sample_segment_pairs(
    starts: np.ndarray, trajs: np.ndarray, length: int, n: int, rng: np.random.Generator, *, field: str, exclude: set | None = None
) -> QuerySet:
    """``n`` distinct unordered pairs of distinct segments drawn uniformly from ``starts``.

    ``exclude``: a set of (min_start, max_start) keys that must not be drawn (to keep sets
    disjoint); drawn keys are added to it.
    """
    m = starts.shape[0]
    avail = max_distinct_pairs(m) - (len(exclude) if exclude else 0)
    if n > avail:
        raise QueryError(
            f"{field}={n} exceeds the {max(avail, 0)} distinct segment pairs available "
            f"({m} valid segment positions of length {length}); lower {field} or the segment length"
        )
    seen = exclude if exclude is not None else set()
    ia_all, ib_all = [], []
    need = n
    while need > 0:
        k = max(2 * need, 64)
        ia = rng.integers(0, m, k)
        ib = rng.integers(0, m, k)
        for a, b in zip(ia.tolist(), ib.tolist()):
            if a == b:
                continue
            key = (a, b) if a < b else (b, a)
            if key in seen:
                continue
            seen.add(key)
            ia_all.append(a)
            ib_all.append(b)
            need -= 1
            if need == 0:
                break
    ia = np.asarray(ia_all, np.int64)
    ib = np.asarray(ib_all, np.int64)
    full = np.full(n, length, np.int64)
    return QuerySet(starts[ia], full, starts[ib], full.copy(), trajs[ia], trajs[ib])


def sample_success_failure_pairs(
    dataset: TrajectoryDataset, traj_idx: np.ndarray, n: int, rng: np.random.Generator, *, field: str, exclude: set | None = None
) -> QuerySet:
    """``n`` distinct (success, failure) pairs of whole trajectories, slot order randomised
    (which slot holds the success is a fair coin per pair)."""
    succ = traj_idx[dataset.success[traj_idx]]
    fail = traj_idx[~dataset.success[traj_idx]]
    total = succ.size * fail.size - (len(exclude) if exclude else 0)
    if n > total:
        raise QueryError(
            f"{field}={n} exceeds the {max(total, 0)} distinct (success, failure) pairs available "
            f"({succ.size} successes x {fail.size} failures); lower {field}"
        )
    seen = exclude if exclude is not None else set()
    codes = [c for c in rng.permutation(succ.size * fail.size).tolist()]
    si, fi = [], []
    for c in codes:
        key = (int(succ[c // fail.size]), int(fail[c % fail.size]))
        if key in seen:
            continue
        seen.add(key)
        si.append(key[0])
        fi.append(key[1])
        if len(si) == n:
            break
    si = np.asarray(si, np.int64)
    fi = np.asarray(fi, np.int64)
    qs = QuerySet(dataset.starts[si], dataset.lengths[si], dataset.starts[fi], dataset.lengths[fi], si, fi)
    return qs.swap(rng.random(n) < 0.5)


def gather_segments(states: np.ndarray, start: np.ndarray, length: np.ndarray, max_len: int) -> tuple[np.ndarray, np.ndarray]:
    """Features ``[n, max_len, D]`` and masks ``[n, max_len]`` for segments (start, length).

    Steps past a segment's length are masked out (their features repeat a valid state)."""
    offs = np.arange(max_len)
    mask = offs[None, :] < length[:, None]
    idx = start[:, None] + np.minimum(offs[None, :], np.maximum(length[:, None] - 1, 0))
    return states[idx], mask.astype(np.float32)


def touched_states(num_states: int, sets: list[QuerySet], traj_starts: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Compact the states that any segment of ``sets`` touches.

    Returns ``(rows, reset, remap)``: ``rows`` int64 ``[S]`` the touched global state
    indices in order; ``reset`` bool ``[S]`` True where a new contiguous run or a new
    trajectory starts (prefix sums restart there); ``remap`` int64 ``[num_states]`` global
    → compact index (−1 if untouched). Segments are contiguous, so a segment starting at
    global ``s`` occupies compact ``remap[s] … remap[s] + len − 1``.
    """
    rows = covered_rows(num_states, sets)
    remap = np.full(num_states, -1, np.int64)
    remap[rows] = np.arange(rows.size)
    is_traj_start = np.zeros(num_states, bool)
    is_traj_start[traj_starts] = True
    gap = np.ones(rows.size, bool)
    gap[1:] = rows[1:] != rows[:-1] + 1
    reset = gap | is_traj_start[rows]
    return rows, reset, remap
