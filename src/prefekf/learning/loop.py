"""The active-learning loop: pure step functions, compiled once, and a thin host loop.

:func:`make_steps` turns a method, a model and a task into four pure, jittable functions
(:class:`Steps`) that every driver shares — :func:`run_loop` here, and an annotation
server that feeds them one human answer at a time:

    init(key, warmup_pairs)                   -> belief
    update(key, belief, pair)                 -> (belief, info)
    acquire_evaluate(k_sample, k_score, belief, asked)
                                              -> (next index, its score, test predictive)
    evaluate(key, belief)                     -> test predictive

``acquire_evaluate`` is one fused pass: it samples M models once and, for an acquisition
that scores the pool, scores pool and test pairs with one shared state index (with
held-out pairs they cover nearly the same states, so one pass instead of two); random
querying is an acquisition like the others (its scores need no model pass, so the pass
covers the test pairs only). :func:`compile_steps` compiles them ahead of time once per
run, so compile time is reported apart from the per-step timings.

Per label the host loop asks the pool query chosen by the previous pass, takes the
oracle's label, updates, and runs the next pass; after warm-up (step 0) and after every
label it records test log-likelihood, accuracy, ECE, Brier, wall times and the method's
update diagnostics (``info_*``).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .config import ConfigError, RunConfig
from ..maths.evaluation.metrics import evaluate, reliability
from ..maths.reward_model import FittedMLP, RewardMLP
from ..posteriors import METHODS, PosteriorMethod
from ..data.pairs import QueryError
from .schedule import pass_cost, pass_keys, plan_pass, run_pass, step_keys
from .passes import make_passes, refresh_group_count, resolved_scoring
from .task import Task

__all__ = [
    "Steps", "make_steps", "compile_steps", "CompiledSteps", "build_method", "resolve_beta", "run_loop", "LoopResult",
    "LoopCheckpoint", "METRIC_COLUMNS", "step_keys", "pass_keys",
]

#: Columns every metrics row has (plus ``info_*`` diagnostics of the method's update).
METRIC_COLUMNS = ("step", "num_labels", "test_loglik", "test_acc", "ece", "brier", "update_s", "acquire_s", "eval_s",
                  "query_index", "query_label", "query_score", "scoring_ess")


def resolve_beta(config: RunConfig, max_len: int) -> float:
    """The model's BT temperature: ``model.beta`` or 1 / segment length."""
    return float(config.model.beta) if config.model.beta is not None else 1.0 / max_len


def build_method(config: RunConfig, obs_dim: int, max_len: int, *, fitted: Any = None) -> tuple[RewardMLP, PosteriorMethod]:
    """The reward model and posterior method a config describes (``max_len``: the padded
    segment length, which sets the default BT temperature; ``fitted``: θ* fitted before the
    method, on image data with ``--head-fit finetuned`` the fine-tuned head, :class:`~prefekf.maths.reward_model.FittedMLP`)."""
    kw = dict(obs_dim=obs_dim, hidden=config.model.hidden, activation=config.model.activation)
    model = RewardMLP(**kw) if fitted is None else FittedMLP(**kw, fitted=fitted)
    mc = config.method
    cfg = mc.method_config()
    try:
        method = METHODS[mc.name][0](model, cfg, beta=resolve_beta(config, max_len))
    except (TypeError, ValueError) as e:
        raise ConfigError(f"method={mc.name!r}: {e}") from e
    return model, method


class Steps(NamedTuple):
    """The loop's pure step functions (see the module docstring and :mod:`prefekf.learning.passes`).

    init(key, warmup_pairs) -> belief
    update(key, belief, pair) -> (belief, info)
    acquire_evaluate(k_sample, k_score, belief, asked) -> (index, score, test_p)   exact, stateless
    evaluate(key, belief) -> test_p
    scoring_start(k_sample, k_score, belief, asked) -> (index, score, test_p, cache, ess)
    scoring_step(k_sample, k_score, belief, asked, cache) -> (index, score, test_p, cache, ess)
    scoring_rebuild(saved, belief) -> cache
    """

    init: Callable[..., Any]
    update: Callable[..., tuple[Any, Any]]
    acquire_evaluate: Callable[..., tuple[Any, Any, Any]]
    evaluate: Callable[..., Any]
    scoring_start: Callable[..., Any]
    scoring_step: Callable[..., Any]
    scoring_rebuild: Callable[..., Any]


def make_steps(config: RunConfig, task: Task, model: RewardMLP, method: PosteriorMethod) -> Steps:
    """The step functions of a run (pure and jittable; nothing is compiled here)."""
    capacity = task.warmup.size + config.budget
    passes = make_passes(config, task, model, method, resolve_beta(config, task.max_len))

    def init(key, warmup):
        return method.init(key, warmup, capacity)

    return Steps(init=init, update=method.update, acquire_evaluate=passes.exact, evaluate=passes.evaluate,
                 scoring_start=passes.start, scoring_step=passes.step, scoring_rebuild=passes.rebuild)


class CompiledSteps(NamedTuple):
    init: Any
    update: Any
    acquire_evaluate: Any
    evaluate: Any
    scoring_start: Any
    scoring_step: Any


def compile_steps(steps: Steps, key: Any, warmup: Any, pair: Any, num_pool: int, *, donate: bool = True
                  ) -> tuple[CompiledSteps, Any, dict[str, float]]:
    """Compile every step ahead of time for the run's fixed shapes; returns the compiled
    steps, the belief's abstract shape and the compile time per step (seconds). With
    ``donate`` the scoring cache is donated to ``scoring_step``, which updates it in place
    (a driver that passes one cache to several speculative steps sets it False)."""
    compile_s: dict[str, float] = {}

    def aot(name, fn, *args, donate=()):
        t0 = time.perf_counter()
        c = jax.jit(fn, donate_argnums=donate).lower(*args).compile()
        compile_s[name] = compile_s.get(name, 0.0) + time.perf_counter() - t0
        return c

    init_c = aot("init", steps.init, key, warmup)
    belief = jax.eval_shape(steps.init, key, warmup)
    asked = jax.ShapeDtypeStruct((num_pool,), jnp.bool_)
    update_c = aot("update", steps.update, key, belief, pair)
    start_c = aot("acquire", steps.scoring_start, key, key, belief, asked)
    cache = jax.eval_shape(steps.scoring_start, key, key, belief, asked)[3]
    if jax.tree.leaves(cache):  # amortised: the pass keeps a cache between labels
        step_c = aot("acquire", steps.scoring_step, key, key, belief, asked, cache, donate=(4,) if donate else ())
        # every predictive, the last included, comes from the weighted draws: the
        # test-only pass is compiled on first use, if a driver ever asks for it
        eval_c = jax.jit(steps.evaluate)
    else:  # exact: every pass starts afresh; the last step evaluates the test pairs only
        step_c = lambda k_sample, k_score, belief, asked, cache: start_c(k_sample, k_score, belief, asked)  # noqa: E731
        eval_c = aot("evaluate", steps.evaluate, key, belief)
    # the stateless exact pass, for drivers that want it (compiled on first use)
    return CompiledSteps(init_c, update_c, jax.jit(steps.acquire_evaluate), eval_c, start_c, step_c), belief, compile_s


@dataclass
class LoopCheckpoint:
    """Where a run stands after step ``len(rows) − 1``: enough to continue it exactly.

    ``scoring``: with amortised scoring, the saved part of the scoring cache *before* the
    last pass (draws, their beliefs and the refresh counter, not the probabilities), so
    resuming reruns that pass and gets the same next query; None otherwise."""

    belief: Any
    rows: list[dict[str, Any]]
    asked: list[int]
    init_s: float = 0.0
    scoring: Any = None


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


def _saved_part(cache: Any) -> Any:
    """The part of an amortised scoring cache a checkpoint keeps (host copies, taken before
    the cache is donated to the next pass): draws, their beliefs, the refresh counter, and
    with a re-basing method the offset the draws were scored with."""
    kept = (cache.z, cache.means, cache.covs, cache.step) + ((cache.offset,) if cache.offset is not None else ())
    return tuple(np.asarray(a) for a in kept)


class _Scored(NamedTuple):
    """One pass's result for the host loop: the test predictive, the time counted as
    evaluation, the next query (index, score, acquisition time; None after the last
    label) and the draws' effective sample size."""

    test_p: Any
    eval_s: float
    query: tuple[int, float, float] | None
    ess: float


class _Scorer:
    """The host loop's scoring state between passes: the scoring cache, its saved part
    before the last pass (what a checkpoint keeps) and the full passes run."""

    def __init__(self, compiled: "CompiledSteps", keys: Any, config: RunConfig, method: PosteriorMethod, cache: Any,
                 amortised: bool, scores_pool: bool):
        self.compiled, self.keys, self.budget, self.m = compiled, keys, config.budget, method.num_samples
        self.amortised, self.scores_pool = amortised, scores_pool
        self.groups = refresh_group_count(config, method.num_samples)
        self.cache, self.saved, self.passes = cache, None, 0.0

    def after_step(self, t: int, belief: Any, asked: Any) -> _Scored:
        """The pass after step t (:func:`prefekf.learning.schedule.plan_pass`), timed."""
        plan = plan_pass(t, self.keys, budget=self.budget, amortised=self.amortised, scores_pool=self.scores_pool,
                         has_cache=self.cache is not None)
        if plan.kind != "evaluate":
            self.saved = _saved_part(self.cache) if self.amortised and self.cache is not None else None
        t0 = time.perf_counter()
        res = run_pass(self.compiled, plan, belief, asked, self.cache, self.m)
        jax.block_until_ready(res.test_p)
        pass_s = time.perf_counter() - t0
        self.cache = res.cache
        self.passes += pass_cost(plan, res.cache, self.amortised, self.groups)
        query = (res.index, res.score, pass_s if plan.acquires else 0.0) if plan.asks else None
        return _Scored(res.test_p, 0.0 if plan.acquires else pass_s, query, res.ess)


def _info_row(info: Any, keys: list[str]) -> dict[str, float]:
    return {f"info_{k}": float(np.asarray(getattr(info, k))) if info is not None else float("nan") for k in keys}


def run_loop(
    config: RunConfig, task: Task, model: RewardMLP, method: PosteriorMethod, *,
    on_step: Callable[[dict[str, Any], LoopCheckpoint], None] | None = None, resume: LoopCheckpoint | None = None,
    on_phase: Callable[[str], None] | None = None,
) -> LoopResult:
    """Warm-up, then ``config.budget`` rounds of select → label → update.

    ``on_step(row, checkpoint)`` is called after every recorded step (step 0 included);
    ``resume`` continues from a checkpoint of the same config and seed, giving the same
    non-timing metrics as an uninterrupted run. ``on_phase`` hears "compiling", "warm-up"
    and "querying" as they start.
    """
    phase = on_phase or (lambda _: None)
    steps = make_steps(config, task, model, method)
    k_init, keys = step_keys(config)
    warm, one = task.warmup_pairs(), task.pool_pair(0)
    phase("compiling")
    compiled, belief_shape, compile_s = compile_steps(steps, k_init, warm, one, task.pool.size)
    scores_pool = config.acquisition.name != "random"
    amortised = resolved_scoring(config, method) == "amortised"
    out_shape = jax.eval_shape(steps.update, k_init, belief_shape, one)[1]
    info_keys = [k for k in getattr(out_shape, "_fields", ()) if np.ndim(getattr(out_shape, k)) == 0]

    if resume is None:
        phase("warm-up")
        belief, init_s = _timed(compiled.init, k_init, warm)
        rows: list[dict[str, Any]] = []
        asked_list: list[int] = []
        saved = None
    else:
        belief, rows, asked_list, init_s, saved = resume.belief, list(resume.rows), list(resume.asked), resume.init_s, resume.scoring
    asked = jnp.zeros((task.pool.size,), bool).at[jnp.asarray(asked_list, jnp.int32)].set(True) if asked_list else \
        jnp.zeros((task.pool.size,), bool)
    cache = None if saved is None else jax.jit(steps.scoring_rebuild)(saved, belief)
    scorer = _Scorer(compiled, keys, config, method, cache, amortised, scores_pool)

    def record(step, update_s, acquire_s, query, info, p, eval_s, ess):
        t0 = time.perf_counter()
        p = np.asarray(p, np.float64)
        idx, label, sc = query
        row = {"step": step, "num_labels": task.warmup.size + step, **evaluate(p, task.test_y), "update_s": update_s,
               "acquire_s": acquire_s, "eval_s": eval_s + time.perf_counter() - t0, "query_index": idx,
               "query_label": label, "query_score": sc, "scoring_ess": ess, **_info_row(info, info_keys)}
        rows.append(row)
        if on_step is not None:
            on_step(row, LoopCheckpoint(belief=belief, rows=rows, asked=asked_list, init_s=init_s, scoring=scorer.saved))
        return p

    phase("querying")
    t0 = len(rows) - 1 if rows else 0
    scored = scorer.after_step(t0, belief, asked)
    p = scored.test_p
    if not rows:
        p = record(0, 0.0, 0.0, (-1, float("nan"), float("nan")), None, scored.test_p, scored.eval_s, scored.ess)
    for t in range(t0 + 1, config.budget + 1):
        idx, sc, acquire_s = scored.query
        if idx < 0:
            raise QueryError("the pool is exhausted: every query has been asked")
        asked = asked.at[idx].set(True)
        asked_list.append(idx)
        y = float(task.pool_y[idx])
        (belief, info), update_s = _timed(compiled.update, keys[t, 2], belief, task.pool_pair(idx))
        scored = scorer.after_step(t, belief, asked)
        p = record(t, update_s, acquire_s, (idx, y, sc), info, scored.test_p, scored.eval_s, scored.ess)

    summary = {
        "init_s": init_s,
        "compile_s": compile_s,
        "total_update_s": float(sum(r["update_s"] for r in rows)),
        "total_acquire_s": float(sum(r["acquire_s"] for r in rows)),
        "total_eval_s": float(sum(r["eval_s"] for r in rows)),
        "num_samples": method.num_samples,
        "capacity": task.warmup.size + config.budget,
        "scoring": resolved_scoring(config, method),
        "scoring_passes": scorer.passes,
    }
    return LoopResult(rows, belief, summary, np.asarray(asked_list, np.int64), p, reliability(p, task.test_y))
