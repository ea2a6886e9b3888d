"""A task: what the loop needs from a dataset — split, pool, test set, warm-up pairs,
their labels and the normalised features — built by :func:`prepare_task`.

Query modes are strategies (:class:`SegmentQueries`, :class:`TrajectoryQueries`): how
many distinct pairs a set of trajectories supplies and how to draw them; the labels come
from the dataset's annotator (:func:`prefekf.data.oracles.make_annotator`), the only place
labels are made. Everything is deterministic in the run seed.

The test split (``task.test_split``): held-out *pairs* (the paper's "held-out set of test
queries": distinct from the pool and warm-up pairs, from the same trajectories; the
normalisation statistics come only from states a pool or warm-up segment covers) or
held-out *trajectories* (stricter; statistics from the training trajectories). See
:mod:`prefekf.data.pairs`.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .config import RunConfig
from ..data.datasets import TrajectoryDataset, load_dataset
from ..maths.reward_model import LabelledPairs
from ..data.features import resolve_features
from ..data.oracles import TEST_STREAM, make_annotator
from ..data.pairs import (
    DEFAULT_POOL_SIZE,
    DEFAULT_TEST_SIZE,
    Normalizer,
    QueryError,
    QuerySet,
    covered_rows,
    fit_normalizer,
    fit_normalizer_rows,
    gather_segments,
    max_distinct_pairs,
    sample_segment_pairs,
    sample_success_failure_pairs,
    split_trajectories,
    valid_segment_starts,
)

__all__ = ["Task", "prepare_task", "draw_queries", "DrawnQueries", "covered_trajectories", "SegmentQueries", "TrajectoryQueries", "query_mode"]

log = logging.getLogger(__name__)


class SegmentQueries:
    """Dense rewards: pairs of fixed-length segments at random valid positions."""

    name = "segments"

    def __init__(self, dataset: TrajectoryDataset, length: int):
        self.dataset, self.max_len = dataset, int(length)

    def positions(self, traj: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return valid_segment_starts(self.dataset, traj, self.max_len)

    def supply(self, traj: np.ndarray) -> int:
        return max_distinct_pairs(self.positions(traj)[0].size)

    def check(self, train_traj: np.ndarray, test_traj: np.ndarray) -> None:
        n_tr, n_te = self.positions(train_traj)[0].size, self.positions(test_traj)[0].size
        if n_tr < 2 or n_te < 2:
            raise QueryError(
                f"{self.dataset.source or self.dataset.name}: segment_length={self.max_len} leaves {n_tr} training and {n_te} test "
                f"segment positions (longest trajectory has {int(self.dataset.lengths.max())} steps); lower segment_length"
            )

    def draw(self, traj: np.ndarray, n: int, rng: np.random.Generator, *, field: str, exclude: set | None) -> QuerySet:
        starts, trajs = self.positions(traj)
        return sample_segment_pairs(starts, trajs, self.max_len, n, rng, field=field, exclude=exclude)


class TrajectoryQueries:
    """Sparse success/failure feedback (SOAR): whole trajectories, one success and one
    failure per pair."""

    name = "success_failure"

    def __init__(self, dataset: TrajectoryDataset):
        self.dataset, self.max_len = dataset, int(dataset.lengths.max())

    def supply(self, traj: np.ndarray) -> int:
        n_success = int(self.dataset.success[traj].sum())
        return n_success * (traj.size - n_success)

    def check(self, train_traj: np.ndarray, test_traj: np.ndarray) -> None:
        for traj, what in ((train_traj, "training"), (test_traj, "test")):
            if self.supply(traj) < 1:
                raise QueryError(f"{self.dataset.source or self.dataset.name}: the {what} trajectories need at least one "
                                 f"success and one failure (found {int(self.dataset.success[traj].sum())} of {traj.size} successful)")

    def draw(self, traj: np.ndarray, n: int, rng: np.random.Generator, *, field: str, exclude: set | None) -> QuerySet:
        return sample_success_failure_pairs(self.dataset, traj, n, rng, field=field, exclude=exclude)


def query_mode(dataset: TrajectoryDataset, segment_length: int) -> SegmentQueries | TrajectoryQueries:
    """Success/failure queries for a dataset with success flags, else segment queries."""
    return TrajectoryQueries(dataset) if dataset.success is not None else SegmentQueries(dataset, segment_length)


@dataclass
class Task:
    """Everything the loop needs from the data, in host memory."""

    dataset: TrajectoryDataset
    mode: str                 # "segments" | "success_failure"
    max_len: int              # padded segment length
    normalizer: Normalizer
    states: np.ndarray        # [T, D] normalised observations (all trajectories)
    pool: QuerySet
    pool_y: np.ndarray        # [P] oracle labels, fixed up front
    warmup: QuerySet
    warmup_y: np.ndarray
    test: QuerySet
    test_y: np.ndarray
    flip_rate: float          # label flips vs ground truth on the test set
    train_traj: np.ndarray    # trajectories of the pool/warm-up pairs
    test_traj: np.ndarray     # trajectories of the test pairs (the same ones with held-out pairs)
    test_split: str = "pairs"
    image: Any = None         # image data: the frozen backbone and what built it (prefekf.learning.image_task.ImageTaskInfo)

    def pairs(self, qs: QuerySet, y: np.ndarray) -> LabelledPairs:
        xa, ma = gather_segments(self.states, qs.a_start, qs.a_len, self.max_len)
        xb, mb = gather_segments(self.states, qs.b_start, qs.b_len, self.max_len)
        return LabelledPairs(xa, ma, xb, mb, np.asarray(y, np.float32), np.ones(qs.size, np.float32))

    def warmup_pairs(self) -> LabelledPairs:
        """The labelled warm-up pairs, batched, as device arrays (``method.init``'s input)."""
        return jax.tree.map(jnp.asarray, self.pairs(self.warmup, self.warmup_y))

    def pool_pair(self, idx: int, label: float | None = None) -> LabelledPairs:
        """Pool query ``idx`` with its label (the oracle's unless ``label`` is given),
        unbatched, as device arrays (``method.update``'s input)."""
        y = self.pool_y[idx : idx + 1] if label is None else np.asarray([label], np.float32)
        one = self.pairs(self.pool.take(np.array([idx])), y)
        return jax.tree.map(lambda a: jnp.asarray(a[0]), one)

    def summary(self) -> dict[str, Any]:
        return {
            "mode": self.mode,
            "test_split": self.test_split,
            "segment_length": self.max_len,
            "pool_size": self.pool.size,
            "test_size": self.test.size,
            "warmup_size": self.warmup.size,
            "num_train_trajectories": int(self.train_traj.size),
            "num_test_trajectories": int(self.test_traj.size),
            "label_flip_rate_test": self.flip_rate,
            "test_label_mean": float(np.mean(self.test_y)) if self.test_y.size else float("nan"),
        }


def _resolve_size(requested: int | None, default: int, available: int, field: str, what: str) -> int:
    if requested is None:
        if available < 1:
            raise QueryError(f"{field}: the data allow no {what}")
        if available < default:
            log.warning("%s: only %d %s available; using all of them (paper default %d)", field, available, what, default)
        return min(default, available)
    if requested > available:
        raise QueryError(f"{field}={requested} exceeds the {max(available, 0)} {what} the data allow; lower {field}")
    return requested


def _sizes(config: RunConfig, train_avail: int, test_avail: int | None, what: str) -> tuple[int, int]:
    """(pool_size, test_size). Held-out trajectories give separate supplies; held-out
    pairs share one (``test_avail=None``): the test set takes its default 3,000 or at most
    a fifth of the pairs, the pool the rest."""
    t, warm = config.task, config.task.warmup
    if test_avail is not None:
        pool = _resolve_size(t.pool_size, DEFAULT_POOL_SIZE, train_avail - warm, "pool_size", f"distinct {what} training pairs")
        return pool, _resolve_size(t.test_size, DEFAULT_TEST_SIZE, test_avail, "test_size", f"distinct {what} test pairs")
    test_cap = train_avail // 5 if t.test_size is None else train_avail - warm - 1
    test = _resolve_size(t.test_size, DEFAULT_TEST_SIZE, test_cap, "test_size", f"distinct {what} test pairs")
    pool = _resolve_size(t.pool_size, DEFAULT_POOL_SIZE, train_avail - warm - test, "pool_size",
                         f"distinct {what} pairs left for the pool after {test} test pairs")
    return pool, test


class DrawnQueries(NamedTuple):
    """The pairs of a task and their labels, before any feature is computed
    (:func:`draw_queries`)."""

    mode: Any                 # SegmentQueries | TrajectoryQueries
    both: QuerySet            # warm-up pairs first, then the pool
    both_y: np.ndarray
    test: QuerySet
    test_y: np.ndarray
    flip_rate: float
    train_traj: np.ndarray
    test_traj: np.ndarray

    def warmup(self, n: int) -> QuerySet:
        return self.both.take(np.arange(n))

    def pool(self, n: int) -> QuerySet:
        return self.both.take(np.arange(n, self.both.size))


def draw_queries(config: RunConfig, ds: TrajectoryDataset) -> DrawnQueries:
    """Hold out the test set, draw pool/warm-up/test pairs and label them (deterministic in
    ``config.seed``; the trajectory split's ``train_traj`` / ``test_traj``)."""
    tc = config.task
    rng = np.random.default_rng([config.seed, 0xD47A])
    by_traj = tc.test_split == "trajectories"
    if by_traj:
        split = split_trajectories(ds, tc.test_fraction, rng)
        train_traj, test_traj = split.train_traj, split.test_traj
    else:
        train_traj = test_traj = np.arange(ds.num_trajectories)
    mode = query_mode(ds, tc.segment_length)
    mode.check(train_traj, test_traj)
    what = "(success, failure)" if mode.name == "success_failure" else "segment"
    pool_size, test_size = _sizes(config, mode.supply(train_traj), mode.supply(test_traj) if by_traj else None, what)
    seen: set = set()
    both = mode.draw(train_traj, pool_size + tc.warmup, rng, field="pool_size", exclude=seen)
    test = mode.draw(test_traj, test_size, rng, field="test_size", exclude=None if by_traj else seen)
    annotator = make_annotator(ds, both, beta=tc.oracle_beta, norm=tc.oracle_norm, seed=config.seed, ties=tc.oracle_ties)
    both_y, test_y = annotator.labels(both, 1), annotator.labels(test, TEST_STREAM)
    if config.budget > both.size - tc.warmup:
        raise QueryError(f"budget={config.budget} exceeds the pool of {both.size - tc.warmup} queries; lower budget or raise pool_size")
    return DrawnQueries(mode, both, both_y, test, test_y, annotator.flip_rate(test, test_y), train_traj, test_traj)


def prepare_task(config: RunConfig, dataset: TrajectoryDataset | None = None) -> Task:
    """Hold out the test set, draw pool/warm-up/test pairs, label them, normalise
    (deterministic in ``config.seed``)."""
    tc = config.task
    ds = dataset if dataset is not None else load_dataset(tc.dataset, seed=tc.dataset_seed)
    q = draw_queries(config, ds)
    warm, pool = q.warmup(tc.warmup), q.pool(tc.warmup)
    train_traj, test_traj = q.train_traj, q.test_traj
    clip = tc.normalize_clip if tc.normalize == "clip" else None
    features = resolve_features(tc.features, ds)
    if tc.test_split == "trajectories":
        normalizer = fit_normalizer(ds, train_traj, clip=clip, features=features)
    else:  # only states some training segment covers; a state only test pairs use stays out
        normalizer = fit_normalizer_rows(ds.observations, covered_rows(ds.observations.shape[0], [warm, pool]), clip=clip,
                                         features=features)
        train_traj, test_traj = covered_trajectories(q.both), covered_trajectories(q.test)
    return Task(dataset=ds, mode=q.mode.name, max_len=q.mode.max_len, normalizer=normalizer, states=normalizer(ds.observations),
                pool=pool, pool_y=q.both_y[tc.warmup:], warmup=warm, warmup_y=q.both_y[: tc.warmup], test=q.test,
                test_y=q.test_y, flip_rate=q.flip_rate, train_traj=train_traj, test_traj=test_traj, test_split=tc.test_split)


def covered_trajectories(qs: QuerySet) -> np.ndarray:
    """The trajectories a set of pairs draws from."""
    return np.unique(np.concatenate([qs.a_traj, qs.b_traj]))
