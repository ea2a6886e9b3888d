"""The active-learning loop: warm-up, then select → label → update, with per-step metrics.

Set-up (:func:`prepare_task`) turns a dataset into a :class:`Task`: a trajectory-level
train/test split, normalised features (statistics from training trajectories only), a
query pool with warm-up pairs drawn from it, a disjoint test set, and the oracle's
labels for all of them, fixed up front.

The loop (:func:`run_loop`) jits every method function once per run (ahead-of-time,
so compile time is measured and reported apart from the per-step timings), then per
label: sample M models → pool probabilities → acquisition scores → arg-max over queries
not yet asked → oracle label → ``update``. After warm-up (step 0) and after every label
it records test log-likelihood, accuracy, ECE, Brier, and wall times.

Timing columns of a metrics row ``t``:
    update_s  — the update with label t (0 at step 0: the warm-up ``init`` is in the summary)
    acquire_s — choosing query t: sampling M models from the belief after step t−1, pool
                probabilities, scores and selection (random querying: selection only)
    eval_s    — sampling + test-set predictions after step t
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from .acquisition import ACQUISITIONS, make_selector, select
from .config import ConfigError, RunConfig
from .datasets import TrajectoryDataset, load_dataset
from .metrics import evaluate, reliability
from .models import LabelledPairs, RewardMLP
from .oracles import bt_labels, fit_bt_oracle, flip_rate, segment_true_returns
from .posteriors import PosteriorMethod, make_method
from .predictive import build_pair_index, make_pair_prob_fn
from .queries import (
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

__all__ = ["Task", "prepare_task", "build_method", "resolve_beta", "run_loop", "LoopResult", "METRIC_COLUMNS"]

log = logging.getLogger(__name__)

#: Columns every metrics row has (plus ``info_*`` diagnostics of the method's update).
METRIC_COLUMNS = (
    "step",
    "num_labels",
    "test_loglik",
    "test_acc",
    "ece",
    "brier",
    "update_s",
    "acquire_s",
    "eval_s",
    "query_index",
    "query_label",
    "query_score",
)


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

    def pairs(self, qs: QuerySet, y: np.ndarray) -> LabelledPairs:
        xa, ma = gather_segments(self.states, qs.a_start, qs.a_len, self.max_len)
        xb, mb = gather_segments(self.states, qs.b_start, qs.b_len, self.max_len)
        return LabelledPairs(xa, ma, xb, mb, np.asarray(y, np.float32), np.ones(qs.size, np.float32))

    def warmup_pairs(self) -> LabelledPairs:
        """The labelled warm-up pairs, batched, as device arrays (``method.init``'s input)."""
        return jax.tree.map(jnp.asarray, self.pairs(self.warmup, self.warmup_y))

    def pool_pair(self, idx: int) -> LabelledPairs:
        """Pool query ``idx`` with its label, unbatched, as device arrays (``method.update``'s input)."""
        one = self.pairs(self.pool.take(np.array([idx])), self.pool_y[idx : idx + 1])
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
        raise QueryError(f"{field}={requested} exceeds the {available} {what} the data allow; lower {field}")
    return requested


def prepare_task(config: RunConfig, dataset: TrajectoryDataset | None = None) -> Task:
    """Hold out the test set, build pool/warm-up/test pairs and their labels, normalise
    (deterministic in seed). ``config.test_split`` picks held-out pairs (the paper) or
    held-out trajectories; see :mod:`prefekf.queries`."""
    ds = dataset if dataset is not None else load_dataset(config.dataset, seed=config.dataset_seed)
    rng = np.random.default_rng([config.seed, 0xD47A])
    by_traj = config.test_split == "trajectories"
    if by_traj:
        split = split_trajectories(ds, config.test_fraction, rng)
        train_traj, test_traj = split.train_traj, split.test_traj
    else:
        train_traj = test_traj = np.arange(ds.num_trajectories)
    where = ds.source or ds.name

    def sizes(train_avail: int, test_avail: int | None, what: str) -> tuple[int, int]:
        """(pool_size, test_size). Held-out trajectories give separate supplies; held-out
        pairs share one (``test_avail=None``): the test set takes its default 3,000 or at
        most a fifth of the pairs, the pool the rest."""
        if test_avail is not None:
            pool = _resolve_size(config.pool_size, DEFAULT_POOL_SIZE, train_avail - config.warmup, "pool_size", f"distinct {what} training pairs")
            return pool, _resolve_size(config.test_size, DEFAULT_TEST_SIZE, test_avail, "test_size", f"distinct {what} test pairs")
        test_cap = train_avail // 5 if config.test_size is None else train_avail - config.warmup - 1
        test = _resolve_size(config.test_size, DEFAULT_TEST_SIZE, test_cap, "test_size", f"distinct {what} test pairs")
        pool = _resolve_size(config.pool_size, DEFAULT_POOL_SIZE, train_avail - config.warmup - test, "pool_size",
                             f"distinct {what} pairs left for the pool after {test} test pairs")
        return pool, test

    seen: set = set()
    if ds.success is not None:
        mode, max_len = "success_failure", int(ds.lengths.max())
        n_s_tr = int(ds.success[train_traj].sum())
        n_s_te = int(ds.success[test_traj].sum())
        pool_size, test_size = sizes(n_s_tr * (train_traj.size - n_s_tr), n_s_te * (test_traj.size - n_s_te) if by_traj else None,
                                     "(success, failure)")
        both, both_y = sample_success_failure_pairs(ds, train_traj, pool_size + config.warmup, rng, field="pool_size", exclude=seen)
        test, test_y = sample_success_failure_pairs(ds, test_traj, test_size, rng, field="test_size", exclude=None if by_traj else seen)
        warm, warm_y = both.take(np.arange(config.warmup)), both_y[: config.warmup]
        pool, pool_y = both.take(np.arange(config.warmup, both.size)), both_y[config.warmup :]
        flips = 0.0
    else:
        mode, max_len = "segments", config.segment_length
        tr_starts, tr_traj = valid_segment_starts(ds, train_traj, max_len)
        te_starts, te_traj = valid_segment_starts(ds, test_traj, max_len) if by_traj else (tr_starts, tr_traj)
        if tr_starts.size < 2 or te_starts.size < 2:
            raise QueryError(
                f"{where}: segment_length={max_len} leaves {tr_starts.size} training and {te_starts.size} test "
                f"segment positions (longest trajectory has {int(ds.lengths.max())} steps); lower segment_length"
            )
        pool_size, test_size = sizes(max_distinct_pairs(tr_starts.size), max_distinct_pairs(te_starts.size) if by_traj else None, "segment")
        both = sample_segment_pairs(tr_starts, tr_traj, max_len, pool_size + config.warmup, rng, field="pool_size", exclude=seen)
        test = sample_segment_pairs(te_starts, te_traj, max_len, test_size, rng, field="test_size", exclude=None if by_traj else seen)
        warm = both.take(np.arange(config.warmup))
        pool = both.take(np.arange(config.warmup, both.size))
        ra, rb = segment_true_returns(ds, both)
        oracle = fit_bt_oracle(ra, rb, beta=config.oracle_beta, norm=config.oracle_norm)  # statistics from training pairs only
        both_y = bt_labels(config.seed * 2 + 1, oracle.probs(ra, rb))
        ta, tb = segment_true_returns(ds, test)
        test_y = bt_labels(config.seed * 2 + 2, oracle.probs(ta, tb))
        warm_y, pool_y = both_y[: config.warmup], both_y[config.warmup :]
        flips = flip_rate(test_y, ta, tb)

    if config.budget > pool.size:
        raise QueryError(f"budget={config.budget} exceeds the pool of {pool.size} queries; lower budget or raise pool_size")
    if by_traj:
        normalizer = fit_normalizer(ds, train_traj)
    else:  # only states some training segment covers; a state only test pairs use stays out
        normalizer = fit_normalizer_rows(ds.observations, covered_rows(ds.observations.shape[0], [warm, pool]))
        train_traj = np.unique(np.concatenate([both.a_traj, both.b_traj]))
        test_traj = np.unique(np.concatenate([test.a_traj, test.b_traj]))
    states = normalizer(ds.observations)
    return Task(ds, mode, max_len, normalizer, states, pool, pool_y, warm, warm_y, test, test_y, flips, train_traj, test_traj,
                config.test_split)


def resolve_beta(config: RunConfig, max_len: int) -> float:
    """The model's BT temperature: ``config.model_beta`` or 1 / segment length."""
    return float(config.model_beta) if config.model_beta is not None else 1.0 / max_len


def build_method(config: RunConfig, obs_dim: int, max_len: int) -> tuple[RewardMLP, PosteriorMethod]:
    """The reward model and posterior method a config describes (``max_len``: the padded
    segment length, which sets the default BT temperature)."""
    model = RewardMLP(obs_dim=obs_dim, hidden=config.hidden, activation=config.activation)
    overrides = dict(config.method_options)
    if config.num_samples is not None:
        overrides.setdefault("num_members" if config.method == "ensemble" else "num_samples", config.num_samples)
    if config.method == "ekf":
        overrides.setdefault("subspace_dim", config.subspace_dim)
        overrides.setdefault("subspace", config.subspace)
    try:
        method = make_method(config.method, model, beta=resolve_beta(config, max_len), **overrides)
    except (TypeError, ValueError) as e:
        raise ConfigError(f"method={config.method!r}: {e}") from e
    return model, method


@dataclass
class LoopResult:
    rows: list[dict[str, Any]]
    state: Any
    summary: dict[str, Any]
    asked: np.ndarray                # pool indices in the order asked
    test_probs: np.ndarray           # final predictive probabilities on the test set
    reliability: dict[str, list]     # final reliability diagram (10 bins)


def _timed(fn: Callable, *args):
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn(*args))
    return out, time.perf_counter() - t0


def run_loop(
    config: RunConfig,
    task: Task,
    model: RewardMLP,
    method: PosteriorMethod,
    *,
    on_step: Callable[[dict[str, Any]], None] | None = None,
) -> LoopResult:
    """Warm-up, then ``config.budget`` rounds of select → label → update."""
    key = jax.random.PRNGKey(config.seed)
    k_init, k_loop = jax.random.split(key)
    active = config.acquisition != "random"
    m = method.num_samples
    capacity = task.warmup.size + config.budget
    warm = task.warmup_pairs()
    one = task.pool_pair(0)

    score = ACQUISITIONS[config.acquisition]
    beta = resolve_beta(config, task.max_len)
    traj_starts = task.dataset.starts
    test_fn = make_pair_prob_fn(model, build_pair_index(task.states, task.test, traj_starts), beta=beta,
                                model_chunk=config.model_chunk, state_chunk=config.state_chunk)
    n_pool = task.pool.size
    if active:
        choose = make_selector(config.selection, config.selection_power)
        # Pool and test pairs share one index: with held-out pairs they cover nearly the
        # same states, so one pass of the M sampled models scores the pool for the next
        # query and gives the current belief's test predictive (≈ 45 % less work than two).
        joint_fn = make_pair_prob_fn(model, build_pair_index(task.states, QuerySet.concatenate([task.pool, task.test]), traj_starts),
                                     beta=beta, model_chunk=config.model_chunk, state_chunk=config.state_chunk)

        def acquire_eval(key, state, asked):
            k_s, k_a = jax.random.split(key)
            probs = joint_fn(method.sample(k_s, state, m))  # [P + T, M]
            # fold_in: the arg-max rule's key stream is unchanged by the selection key
            idx, sc = choose(jax.random.fold_in(k_a, 1), score(k_a, probs[:n_pool]), asked)
            return idx, sc, jnp.mean(probs[n_pool:], axis=-1)
    else:
        def acquire(key, state, asked):
            del state
            return select(score(key, jnp.zeros((asked.shape[0], 1))), asked)

    def evaluate_fn(key, state):
        return jnp.mean(test_fn(method.sample(key, state, m)), axis=-1)

    compile_s: dict[str, float] = {}

    def aot(name, fn, *args, static=()):
        t0 = time.perf_counter()
        c = jax.jit(fn, static_argnums=static).lower(*args).compile()
        compile_s[name] = time.perf_counter() - t0
        return c

    init_c = aot("init", lambda k, w: method.init(k, w, capacity), k_init, warm)
    state, init_s = _timed(init_c, k_init, warm)
    asked = jnp.zeros((n_pool,), bool)
    update_c = aot("update", method.update, k_init, state, one)
    eval_c = aot("evaluate", evaluate_fn, k_init, state)
    if active:
        acquire_eval_c = aot("acquire", acquire_eval, k_init, state, asked)
    else:
        acquire_c = aot("acquire", acquire, k_init, state, asked)

    rows: list[dict[str, Any]] = []
    asked_list: list[int] = []
    info_keys: list[str] = []

    def record(step, update_s, acquire_s, q_idx, q_label, q_score, info, p, eval_s):
        t0 = time.perf_counter()
        p = np.asarray(p, np.float64)
        row = {"step": step, "num_labels": task.warmup.size + step, **evaluate(p, task.test_y),
               "update_s": update_s, "acquire_s": acquire_s, "eval_s": eval_s + time.perf_counter() - t0,
               "query_index": q_idx, "query_label": q_label, "query_score": q_score}
        for k in info_keys:
            row[f"info_{k}"] = float(np.asarray(getattr(info, k))) if info is not None else float("nan")
        rows.append(row)
        if on_step is not None:
            on_step(row)
        return p

    def predict_and_next(t, state, asked):
        """Test predictive of ``state`` and, while labels remain, the next query with the
        time of its pass: ``(p, eval_s, next)``."""
        k_eval, k_acq = keys[t, 0], keys[t, 1]
        if active and t < config.budget:
            (idx, sc, p), acquire_s = _timed(acquire_eval_c, k_acq, state, asked)
            return p, 0.0, (int(idx), float(sc), acquire_s)
        p, eval_s = _timed(eval_c, k_eval, state)
        return p, eval_s, None

    # Info fields are known from the compiled update's output structure.
    out_shape = jax.eval_shape(method.update, k_init, state, one)[1]
    info_keys = [k for k in getattr(out_shape, "_fields", ()) if np.ndim(getattr(out_shape, k)) == 0]
    keys = jax.random.split(k_loop, 3 * (config.budget + 1)).reshape(config.budget + 1, 3, -1)
    p, eval_s, nxt = predict_and_next(0, state, asked)
    p = record(0, 0.0, 0.0, -1, float("nan"), float("nan"), None, p, eval_s)
    for t in range(1, config.budget + 1):
        if active:
            idx, sc, acquire_s = nxt
        else:
            (idx, sc), acquire_s = _timed(acquire_c, keys[t, 1], state, asked)
            idx, sc = int(idx), float(sc)
        if idx < 0:
            raise QueryError("the pool is exhausted: every query has been asked")
        asked = asked.at[idx].set(True)
        asked_list.append(idx)
        y = float(task.pool_y[idx])
        pair = task.pool_pair(idx)
        (state, info), update_s = _timed(update_c, keys[t, 2], state, pair)
        p, eval_s, nxt = predict_and_next(t, state, asked)
        p = record(t, update_s, acquire_s, idx, y, sc, info, p, eval_s)

    summary = {
        "init_s": init_s,
        "compile_s": compile_s,
        "total_update_s": float(sum(r["update_s"] for r in rows)),
        "total_acquire_s": float(sum(r["acquire_s"] for r in rows)),
        "total_eval_s": float(sum(r["eval_s"] for r in rows)),
        "num_samples": m,
        "capacity": capacity,
    }
    return LoopResult(rows, state, summary, np.asarray(asked_list, np.int64), p, reliability(p, task.test_y))
