"""Which scoring pass runs after each step, and what its result is for — written once for
every driver (:func:`prefekf.learning.loop.run_loop`, :class:`prefekf.app.engine.Engine`).

After step t (t = 0 is the warm-up belief, t = B the last label) one pass runs:

- while labels remain (t < B), or always with amortised scoring: a scoring pass with the
  pass keys of step t (:func:`pass_keys`) — ``start`` when no scoring cache exists yet (the
  first pass, or every pass with exact scoring, whose cache is empty), else ``step`` (the
  rolling refresh of amortised scoring). It gives the test predictive and, for t < B, the
  next query;
- after the last label with exact scoring: ``evaluate``, the test pairs only, with the
  evaluation key of step B.

Its time is acquisition time when it chose the next query by scoring the pool (an
acquisition other than random, t < B); otherwise it is evaluation time. Its cost in full
passes is 1, or 1/R for a rolling refresh of one of R groups (a redraw after a re-fit, with
the refresh counter back at 0, costs a full pass).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax

from .config import RunConfig

__all__ = ["step_keys", "pass_keys", "PassPlan", "PassResult", "plan_pass", "run_pass", "pass_cost"]


def step_keys(config: RunConfig) -> tuple[Any, Any]:
    """``(k_init, keys [budget + 1, 3])`` from the run seed: row t holds the keys of step t
    (evaluation, acquisition, update)."""
    k_init, k_loop = jax.random.split(jax.random.key(config.seed))
    return k_init, jax.random.split(k_loop, 3 * (config.budget + 1)).reshape(config.budget + 1, 3)


def pass_keys(keys: Any, t: int) -> tuple[Any, Any]:
    """(sampling, scoring) keys of the pass after step t. The same for every acquisition,
    so an active run and a random run with the same seed share the warm-up belief *and*
    its M posterior draws: their step-0 metrics agree (paired by seed)."""
    return keys[t, 0], keys[t, 1]


class PassPlan(NamedTuple):
    """The pass after step ``t``: ``kind`` ``"start" | "step" | "evaluate"``, its keys,
    whether a query is asked next (``asks``: t < B) and whether its time is acquisition
    time (``acquires``)."""

    t: int
    kind: str
    keys: tuple[Any, ...]
    asks: bool
    acquires: bool


class PassResult(NamedTuple):
    """What a pass returns: the next query (index −1 when none is asked or the pool is
    exhausted), its score, the test predictive ``[T]``, the scoring cache after the pass
    and the effective sample size of the draws it used."""

    index: int
    score: float
    test_p: Any
    cache: Any
    ess: float


def plan_pass(t: int, keys: Any, *, budget: int, amortised: bool, scores_pool: bool, has_cache: bool) -> PassPlan:
    """The pass after step ``t`` (see the module docstring)."""
    asks = t < budget
    if asks or amortised:
        return PassPlan(t, "step" if has_cache else "start", pass_keys(keys, t), asks, scores_pool and asks)
    return PassPlan(t, "evaluate", (keys[t, 0],), False, False)


def run_pass(compiled: Any, plan: PassPlan, belief: Any, asked: Any, cache: Any, num_samples: int) -> PassResult:
    """Run ``plan`` with the compiled steps (:class:`prefekf.learning.loop.CompiledSteps`)."""
    if plan.kind == "evaluate":
        return PassResult(-1, float("nan"), compiled.evaluate(*plan.keys, belief), cache, float(num_samples))
    if plan.kind == "start":
        idx, sc, p, cache, ess = compiled.scoring_start(*plan.keys, belief, asked)
    else:
        idx, sc, p, cache, ess = compiled.scoring_step(*plan.keys, belief, asked, cache)
    return PassResult(int(idx) if plan.asks else -1, float(sc), p, cache, float(ess))


def pass_cost(plan: PassPlan, cache: Any, amortised: bool, groups: int) -> float:
    """The pass's cost in full passes: 1/R for a rolling refresh of one group, else 1."""
    partial = plan.kind == "step" and amortised and int(cache.step) > 0
    return 1.0 / groups if partial else 1.0
