"""Scoring passes: the M posterior models' probabilities on the pool and test pairs, and
the next query from them — exact (fresh draws every label) or amortised.

One pass evaluates M sampled reward networks on every state the pool and test pairs
touch (:mod:`prefekf.data.pair_scoring`). With held-out test pairs the pool and test share one
state index, so one pass scores the pool for the next query *and* gives the current
belief's test predictive. Random querying needs no pool probabilities: its pass covers
the test pairs only.

**Exact** (``acquisition.scoring = "exact"``, the paper): M fresh draws from the current
belief every label, one full pass per label.

**Amortised** (``"amortised"``, for a Gaussian belief over subspace coordinates z, i.e.
PreferenceEKF): the M draws z_m and their per-model probabilities are kept between labels.
Each label redraws one group of M/R draws from the current belief N(μ_t, Σ_t) (rolling
refresh, ``refresh_groups`` = R) and rescoring costs 1/R of a pass; all M draws are then
weighted to the current belief by self-normalised importance sampling with the
balance-heuristic proposal of the groups' beliefs (:func:`prefekf.maths.scoring.amortised.rolling_step`),
and the scores and the test predictive are the weighted estimators (weighted InfoGain,
disagreement, entropy; weighted predictive mean). The first pass draws all M (uniform
weights), so step 0 equals exact scoring. Draws never lag more than R − 1 labels; the
effective sample size of each label's weights is recorded (``scoring_ess``).
Methods without a subspace Gaussian (the baselines) always score exactly.
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp

from ..maths.scoring import amortised
from ..maths.scoring.acquisition import ACQUISITIONS, binary_entropy, epig, epig_quadratic, make_selector, select
from .config import RunConfig
from ..maths.reward_model import RewardMLP
from ..posteriors import PosteriorMethod
from ..data.pair_scoring import build_pair_index, make_pair_prob_fn
from ..data.pairs import QuerySet
from .task import Task

__all__ = ["Passes", "make_passes", "refresh_group_count", "resolved_scoring"]


class Passes(NamedTuple):
    """Pure scoring passes (see the module docstring).

    exact(k_sample, k_score, belief, asked) -> (index, score, test_p)      stateless
    evaluate(key, belief) -> test_p                                         test pairs only
    start(k_sample, k_score, belief, asked) -> (index, score, test_p, cache, ess)
    step(k_sample, k_score, belief, asked, cache) -> (index, score, test_p, cache, ess)
    rebuild(saved, belief) -> cache           the cache from its saved part (resume)
    """

    exact: Callable[..., Any]
    evaluate: Callable[..., Any]
    start: Callable[..., Any]
    step: Callable[..., Any]
    rebuild: Callable[..., Any]
    amortised: bool


def refresh_group_count(config: RunConfig, num_samples: int) -> int:
    """The number of refresh groups amortised scoring uses: the largest divisor of the
    method's M not above ``acquisition.refresh_groups`` (groups must be equal for one
    compiled shape; M = 100 with the default 10 gives 10 groups of 10, M = 6 gives 3 of 2, a
    prime M above the setting gives 1, i.e. exact scoring's fresh draws every label)."""
    m, wanted = num_samples, config.acquisition.refresh_groups
    return max(g for g in range(1, min(wanted, m) + 1) if m % g == 0)


def resolved_scoring(config: RunConfig, method: PosteriorMethod) -> str:
    """``"amortised"`` if asked for and the method has a subspace Gaussian, else ``"exact"``."""
    wants = config.acquisition.scoring == "amortised"
    return "amortised" if wants and method.subspace_gaussian is not None else "exact"


def _pool_scores(acq: Any, n_pool: int) -> tuple[Callable[..., Any], Callable[..., Any]]:
    """The acquisition's score ``(key, probs)`` and weighted score ``(key, probs, w̃)`` over
    the stacked pool + test rows. EPIG's targets are the first ``n_pool`` rows, the pool,
    never the test pairs: ``epig_targets`` drawn ones (estimator ``exact``) or all of them
    (``quadratic``)."""
    if acq.name == "epig" and acq.epig_estimator == "quadratic":
        return (lambda key, probs: epig_quadratic(key, probs, target_rows=n_pool),
                lambda key, probs, w: epig_quadratic(key, probs, w, target_rows=n_pool))
    if acq.name == "epig":
        k = acq.epig_targets
        return (lambda key, probs: epig(key, probs, num_targets=k, target_rows=n_pool),
                lambda key, probs, w: epig(key, probs, w, num_targets=k, target_rows=n_pool))
    return ACQUISITIONS[acq.name], amortised.WEIGHTED_ACQUISITIONS[acq.name]


class _Pass(NamedTuple):
    """What both scoring modes share: the M models' probabilities on the stacked pool +
    test rows (``pass_fn``; test rows only for random querying), the test-only function,
    the scores and the selection rule."""

    method: PosteriorMethod
    m: int
    n_pool: int
    scores_pool: bool
    offset: int                      # first test row in pass_fn's output
    pass_fn: Callable[[Any], Any]    # thetas [M', P] -> probs [rows, M']
    test_fn: Callable[[Any], Any]
    score: Callable[..., Any]        # (key, probs) -> [rows]
    weighted_score: Callable[..., Any]  # (key, probs, w) -> [rows]
    select_from: Callable[..., Any]  # (k_score, pool_scores [P], asked) -> (index, score)

    def evaluate(self, key: Any, belief: Any) -> Any:
        return jnp.mean(self.test_fn(self.method.sample(key, belief, self.m)), axis=-1)

    def pool_scores(self, k_score: Any, probs: Any, weights: Any = None) -> Any:
        """``[P]`` scores of the pool rows. The scores are computed on all P + T rows and the
        ``[P + T]`` result sliced, never the ``[P + T, M]`` matrix (a row slice of it is a
        copy XLA does not fuse away); random querying has no pool rows to score."""
        if not self.scores_pool:
            zeros = jnp.zeros((self.n_pool, 1))
            return self.score(k_score, zeros) if weights is None else self.weighted_score(k_score, zeros, weights)
        full = self.score(k_score, probs) if weights is None else self.weighted_score(k_score, probs, weights)
        return full[: self.n_pool]


def _pass_parts(config: RunConfig, task: Task, model: RewardMLP, method: PosteriorMethod, beta: float) -> _Pass:
    acq, rt = config.acquisition, config.runtime
    n_pool, scores_pool = task.pool.size, acq.name != "random"
    score, weighted_score = _pool_scores(acq, n_pool)
    choose = make_selector(acq.selection, acq.selection_power) if scores_pool else (lambda key, s, asked: select(s, asked))

    def prob_fn(queries: QuerySet) -> Callable[[Any], Any]:
        return make_pair_prob_fn(model, build_pair_index(task.states, queries, task.dataset.starts), beta=beta,
                                 model_chunk=rt.model_chunk, state_chunk=rt.state_chunk, precision=rt.precision)

    def select_from(k_score, pool_scores, asked):
        # fold_in: the arg-max rule's key stream is unchanged by the selection key
        return choose(jax.random.fold_in(k_score, 1), pool_scores, asked)

    test_fn = prob_fn(task.test)
    # pool and test pairs share one index (one pass for both); random querying scores no pool
    pass_fn = prob_fn(QuerySet.concatenate([task.pool, task.test])) if scores_pool else test_fn
    return _Pass(method, method.num_samples, n_pool, scores_pool, n_pool if scores_pool else 0, pass_fn, test_fn, score,
                 weighted_score, select_from)


def make_passes(config: RunConfig, task: Task, model: RewardMLP, method: PosteriorMethod, beta: float) -> Passes:
    """The scoring passes of a run (pure and jittable; nothing is compiled here)."""
    parts = _pass_parts(config, task, model, method, beta)
    if resolved_scoring(config, method) == "exact":
        return _exact_passes(parts)
    return _amortised_passes(parts, refresh_group_count(config, parts.m), config.acquisition.name == "infogain")


def _exact_passes(parts: _Pass) -> Passes:
    """Fresh draws every pass; the cache is empty and the ESS is M."""

    def exact(k_sample, k_score, belief, asked):
        probs = parts.pass_fn(parts.method.sample(k_sample, belief, parts.m))  # [P + T, M], or [T, M] for random querying
        idx, sc = parts.select_from(k_score, parts.pool_scores(k_score, probs), asked)
        return idx, sc, jnp.mean(probs, axis=-1)[parts.offset:]

    full = jnp.asarray(float(parts.m))
    return Passes(exact=exact, evaluate=parts.evaluate, start=lambda ks, kc, b, a: (*exact(ks, kc, b, a), (), full),
                  step=lambda ks, kc, b, a, cache: (*exact(ks, kc, b, a), cache, full),
                  rebuild=lambda saved, b: (), amortised=False)


def _amortised_passes(parts: _Pass, groups: int, with_entropies: bool) -> Passes:
    """Rolling refresh of one group of M/R draws per pass, importance-weighted (module
    docstring). InfoGain keeps the per-model entropies (``with_entropies``): between
    refreshes only the weights change. A method that can replace its subspace
    (PreferenceEKF re-fitting) makes every cached model stale at once: the cache remembers
    the offset its models were scored with and redraws all M (one full pass) when it
    changes."""
    method, m, rebases = parts.method, parts.m, parts.method.rebases
    exact = _exact_passes(parts).exact

    def probs_of_z(belief):
        _, _, basis, shift = method.subspace_gaussian(belief)
        return lambda z: parts.pass_fn(z @ basis.T + shift)

    def weighted(k_score, cache, weights, asked):
        if with_entropies:
            pool_scores = amortised.weighted_infogain_from_entropies(cache.probs, cache.entropies, weights)[:parts.n_pool]
        else:
            pool_scores = parts.pool_scores(k_score, cache.probs, weights)
        idx, sc = parts.select_from(k_score, pool_scores, asked)
        return idx, sc, amortised.weighted_mean(cache.probs, weights)[parts.offset:]

    def fresh(k_sample, belief):
        mean, cov, _, shift = method.subspace_gaussian(belief)
        cache = amortised.init_rolling(k_sample, mean, cov, m, groups, probs_of_z(belief), with_entropies)
        return cache._replace(offset=shift) if rebases else cache, jnp.full((m,), 1.0 / m, cache.probs.dtype)

    def start(k_sample, k_score, belief, asked):
        cache, weights = fresh(k_sample, belief)
        return (*weighted(k_score, cache, weights, asked), cache, amortised.effective_sample_size(weights))

    def step(k_sample, k_score, belief, asked, cache):
        mean, cov, _, shift = method.subspace_gaussian(belief)

        def roll(c):
            return amortised.rolling_step(k_sample, c, mean, cov, probs_of_z(belief))

        if rebases:
            w_dtype = jax.eval_shape(roll, cache)[1].dtype

            def redraw(_):
                new, w = fresh(k_sample, belief)
                return new, w.astype(w_dtype)

            cache, weights = jax.lax.cond(jnp.any(cache.offset != shift), redraw, roll, cache)
        else:
            cache, weights = roll(cache)
        return (*weighted(k_score, cache, weights, asked), cache, amortised.effective_sample_size(weights))

    def rebuild(saved, belief):
        """The cache from its draws, bit-identical to the one the steps built: the first
        pass scored all M draws at once, each later refresh one group of M/R, and a pass
        over M/R models can round differently from the same models inside a pass over M
        (other matrix shapes), so groups refreshed since are rescored on their own. With a
        re-basing method the saved offset comes back too, so that a re-fit in the update
        before the resumed pass still triggers the full redraw."""
        z, means, covs, count, *offset = saved
        fn, g = probs_of_z(belief), m // groups

        def rescore_group(j, probs):
            def rescored(p):  # only groups refreshed since the first pass pay for a pass
                group = fn(jax.lax.dynamic_slice_in_dim(z, j * g, g, 0)).astype(p.dtype)
                return jax.lax.dynamic_update_slice_in_dim(p, group, j * g, 1)

            return jax.lax.cond(j < count, rescored, lambda p: p, probs)

        probs = jax.lax.fori_loop(0, groups, rescore_group, fn(z))
        return amortised.RollingCache(z, probs, means, covs, count, binary_entropy(probs) if with_entropies else None,
                                      offset[0] if offset else None)

    return Passes(exact=exact, evaluate=parts.evaluate, start=start, step=step, rebuild=rebuild, amortised=True)
