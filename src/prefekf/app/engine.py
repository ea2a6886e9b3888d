"""One posterior driven by the loop's step functions, one answer at a time.

:class:`Engine` compiles :func:`prefekf.learning.loop.make_steps` once (:func:`prefekf.learning.loop.compile_steps`)
and moves a :class:`Position` — where a posterior stands — by one answer
(:meth:`Engine.advance`). It follows ``prefekf run``'s key schedule
(:func:`prefekf.learning.schedule.step_keys`): the warm-up answers initialise the belief with
``k_init``; the update that makes step t uses ``keys[t, 2]``; the pass after step t
(next query and test predictive) is the one :func:`prefekf.learning.schedule.plan_pass` plans for step t, as in
``prefekf run``. So the same answers give the same
posterior as ``prefekf run``, bit for bit, and a replay of the recorded answers gives the
live posterior.

Answers (see docs/annotate.md):

- a or b preferred: y = 1 or 0, one update.
- equal: y = 0.5, one update. The Gaussian measurement model of PreferenceEKF takes a
  soft label as it is (innovation y − h); the retraining baselines' Bradley–Terry loss is
  a cross-entropy, which also accepts y = 0.5.
- skip: no update and no key consumed; the pair is marked asked, so it is never asked
  again, and the next pass (same keys, same belief) picks the next-best pair.

In the warm-up the person answers the task's random warm-up pairs; the belief is built
once all have been answered, skipped pairs entering with weight 0 (no data).
"""

from __future__ import annotations

import dataclasses
import hashlib
import time
from dataclasses import dataclass
from typing import Any, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from ..learning.config import RunConfig
from ..learning.loop import build_method, compile_steps, make_steps, resolve_beta
from ..learning.schedule import plan_pass, run_pass, step_keys
from ..learning.passes import resolved_scoring
from ..maths.evaluation.metrics import evaluate
from ..maths.reward_model import pair_probs
from ..learning.task import Task

__all__ = ["Engine", "Position", "Candidate", "posterior_digest", "PHASES"]

PHASES = ("warmup", "pool")


class Candidate(NamedTuple):
    """The pool query a pass chose: its index, acquisition score and the model's p(a ≻ b)."""

    index: int
    score: float
    prob: float


@dataclass(frozen=True)
class Position:
    """Where one posterior stands (immutable; :meth:`Engine.advance` returns a new one)."""

    n: int = 0                                           # answers applied (warm-up and skips included)
    u: int = 0                                           # updates after the warm-up (the key schedule's step)
    warm: tuple[tuple[int, float | None], ...] = ()      # (warm-up pair, label or None for skip)
    belief: Any = None                                   # None until the warm-up is complete
    asked: np.ndarray | None = None                      # bool [P]: pool pairs answered, skips included
    nxt: Candidate | None = None                         # the next pool query (None: warm-up, done or not computed)
    test_p: np.ndarray | None = None                     # [T] test predictive of the belief
    test_loglik: float | None = None
    cache: Any = None                                    # amortised scoring: the draws after the last pass

    @property
    def ready(self) -> bool:
        return self.belief is not None


def posterior_digest(belief: Any) -> str | None:
    """SHA-256 of the posterior's bytes (every state leaf with its dtype and shape); None
    before the warm-up is complete. For PreferenceEKF that is the mean and covariance of
    the subspace coordinates *and* the subspace (basis, offset): the mean and covariance
    alone start at (0, W·I) whatever the warm-up answers were."""
    if belief is None:
        return None
    h = hashlib.sha256()
    for x in jax.tree.leaves(belief):
        a = np.ascontiguousarray(np.asarray(x))
        h.update(f"{a.dtype.str}{a.shape}".encode())
        h.update(a.tobytes())
    return h.hexdigest()


class Engine:
    """The compiled step functions of one config and task, shared by every posterior."""

    def __init__(self, config: RunConfig, task: Task):
        self.config, self.task = config, task
        fitted = task.image.theta_star if task.image is not None else None  # image data: docs/pixels.md
        self.model, self.method = build_method(config, int(task.states.shape[1]), task.max_len, fitted=fitted)
        self.steps = make_steps(config, task, self.model, self.method)
        self.k_init, self.keys = step_keys(config)
        self.scores_pool = config.acquisition.name != "random"
        self.budget, self.num_warmup = config.budget, task.warmup.size
        self.total = self.num_warmup + self.budget
        self.has_labels = bool(task.test_y.size) and bool(np.all(np.isfinite(task.test_y)))
        one = task.pool_pair(0)
        t0 = time.perf_counter()
        # one cache may feed several speculative passes: no donation
        self.compiled, belief_shape, self.compile_s = compile_steps(self.steps, self.k_init, task.warmup_pairs(), one, task.pool.size,
                                                                    donate=False)
        self.amortised = resolved_scoring(config, self.method) == "amortised"
        m, beta = self.method.num_samples, resolve_beta(config, task.max_len)

        def predict(key, belief, pair):
            """Posterior predictive p(a ≻ b) of one pair: mean over the M sampled models."""
            thetas = self.method.sample(key, belief, m)
            batched = jax.tree.map(lambda a: a[None], pair)
            return jnp.mean(jax.vmap(lambda th: pair_probs(self.model, th, batched, beta)[0])(thetas))

        self._predict = jax.jit(predict).lower(self.k_init, belief_shape, one).compile()
        self._init_any = jax.jit(self.steps.init)  # every warm-up pair skipped (an empty set)
        self._inits: dict[tuple, Any] = {}          # warm-up answers -> initial belief (init is deterministic)
        self.compile_s["predict"] = time.perf_counter() - t0 - sum(self.compile_s.values())

    # -- the pieces of a step
    def pool_pair(self, index: int, label: float):
        return self.task.pool_pair(index, label=label)

    def _init(self, warm: Sequence[tuple[int, float | None]]):
        """The belief after the warm-up answers, cached: an undo or a replay in this
        process does not repeat the subspace construction."""
        kept = sorted((i, y) for i, y in warm if y is not None)
        key = tuple(kept)
        if key not in self._inits:
            if len(self._inits) >= 16:
                self._inits.pop(next(iter(self._inits)))
            self._inits[key] = self._init_uncached(kept)
        return self._inits[key]

    def _init_uncached(self, kept: list[tuple[int, float]]):
        """Skipped warm-up pairs enter with weight w = 0 (as padding rows do), so the
        compiled ``init`` serves; only when every pair was skipped is there no data (the
        random subspace of a run without warm-up, compiled for the empty set)."""
        if not kept:
            empty = self.task.pairs(self.task.warmup.take(np.arange(0)), np.zeros(0, np.float32))
            return self._init_any(self.k_init, jax.tree.map(jnp.asarray, empty))
        y, w = np.zeros(self.num_warmup, np.float32), np.zeros(self.num_warmup, np.float32)
        for i, label in kept:
            y[i], w[i] = label, 1.0
        pairs = self.task.pairs(self.task.warmup, y)._replace(w=w)
        return self.compiled.init(self.k_init, jax.tree.map(jnp.asarray, pairs))

    def _test_loglik(self, p: np.ndarray) -> float | None:
        return float(evaluate(p, self.task.test_y)["test_loglik"]) if self.has_labels else None

    def predict_and_next(self, u: int, belief: Any, asked: np.ndarray, cache: Any = None) -> tuple[np.ndarray, Candidate | None, Any]:
        """Test predictive after step u and, while labels remain, the next query: the pass
        of :func:`prefekf.learning.schedule.plan_pass`, as in ``prefekf run`` (amortised scoring's
        cache included); returns (test predictive, candidate, cache after the pass)."""
        plan = plan_pass(u, self.keys, budget=self.budget, amortised=self.amortised, scores_pool=self.scores_pool,
                         has_cache=cache is not None)
        res = run_pass(self.compiled, plan, belief, jnp.asarray(asked), cache, self.method.num_samples)
        p = np.asarray(res.test_p, np.float64)
        if res.index < 0:  # no query is asked after the last label, or the pool is exhausted
            return p, None, res.cache
        prob = self._predict(plan.keys[0], belief, self.task.pool_pair(res.index))
        return p, Candidate(res.index, res.score, float(prob)), res.cache

    def evaluated(self, pos: Position, exclude: np.ndarray | None = None) -> Position:
        """``pos`` with its pass run: next query (avoiding ``exclude``, bool [P]) and test
        predictive."""
        asked = pos.asked if exclude is None else (pos.asked | exclude)
        p, nxt, cache = self.predict_and_next(pos.u, pos.belief, asked, pos.cache)
        return dataclasses.replace(pos, nxt=nxt, test_p=p, test_loglik=self._test_loglik(p), cache=cache)

    # -- positions
    def start(self, *, evaluate: bool = True) -> Position:
        """Before any answer; without warm-up pairs the belief starts at once."""
        pos = Position(asked=np.zeros(self.task.pool.size, bool))
        if self.num_warmup == 0:
            pos = dataclasses.replace(pos, belief=self._init(()))
            if evaluate:
                pos = self.evaluated(pos)
        return pos

    def advance(self, pos: Position, phase: str, index: int, label: float | None, *, evaluate: bool = True):
        """The position after one answer (``label`` None = skip); returns (position, info)
        where info is the method's update diagnostics (None without an update)."""
        if phase == "warmup":
            warm = pos.warm + ((int(index), label),)
            new = dataclasses.replace(pos, n=pos.n + 1, warm=warm)
            if len(warm) < self.num_warmup:
                return new, None
            new = dataclasses.replace(new, belief=self._init(warm))
            return (self.evaluated(new) if evaluate else new), None
        if not pos.ready:
            raise ValueError(f"pool answer {index} before the warm-up is complete")
        asked = pos.asked.copy()
        asked[index] = True
        info = None
        if label is None:
            new = dataclasses.replace(pos, n=pos.n + 1, asked=asked)
        else:
            belief, info = self.compiled.update(self.keys[pos.u + 1, 2], pos.belief, self.pool_pair(index, label))
            new = dataclasses.replace(pos, n=pos.n + 1, u=pos.u + 1, belief=belief, asked=asked)
        return (self.evaluated(new) if evaluate else new), info

    def replay(self, answers: Sequence[tuple[str, int, float | None]]) -> Position:
        """The position after ``answers`` ((phase, index, label) in order). Exact scoring:
        updates only, then one pass for the last position. Amortised scoring keeps draws
        between passes, so every pass the live session ran is run again (each 1/R of a
        pass)."""
        pos = self.start(evaluate=self.amortised)
        for phase, index, label in answers:
            pos, _ = self.advance(pos, phase, index, label, evaluate=self.amortised)
        return self.evaluated(pos) if pos.ready and not self.amortised else pos

    def oracle_label(self, phase: str, index: int) -> float | None:
        """The synthetic annotator's label of a pair (None when the dataset has none)."""
        y = (self.task.warmup_y if phase == "warmup" else self.task.pool_y)[index]
        return float(y) if np.isfinite(y) else None
