"""The annotation loop as a library object: :class:`AnnotationSession`.

    session = AnnotationSession(RunConfig(dataset="hopper-mixed"), "labels.db", annotator="ada")
    q = session.next_query()              # a Query, or None when N = T
    session.answer(q.query_id, "left")    # left | right | equal | skip  (or a | b)
    session.undo()                        # the last answer of this annotator
    session.state()                       # progress, test log-likelihood, posterior digest

Every answer is committed to the store (:mod:`prefekf.app.store`) before the posterior is
updated, and journaled there before it is acknowledged; an existing store is checked
against the session's settings before anything is compiled or opened for writing, so a
refusal changes no file. The update and the next pass run on a background
:class:`~prefekf.app.worker.Worker`.
While the person looks at a query the worker computes the position after each answer
they may give — the more likely side first (the model's prediction), then the other,
then "equal", then "skip" — so the matching one is usually ready when the answer
arrives (:meth:`Engine.advance` with the same keys: a speculative result is bit-identical
to one computed after the answer).

One posterior per annotator by default (posterior key = the annotator); with
``shared_posterior`` every annotator feeds one posterior (key ``*``) in the order the
answers are committed, the budget is shared and progress counts the pooled answers.
Opening a store replays its answers (updates only, then one pass), reaching the live
posterior bit for bit.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import os
import tempfile
import threading
import time
import uuid
from pathlib import Path
from typing import Any, Callable

import numpy as np

from ..learning.config import RunConfig
from ..data.datasets import TrajectoryDataset, load_dataset
from .binding import claim_store, store_meta
from .engine import Engine, Position
from .records import (Conflict, InvalidRequest, Query, QueryTimeout, annotation_task, canonical_answer, check_annotator,
                      dataset_fingerprint, label_of, request_sha, segments_of)
from .store import StoreClaim, now_iso
from .tracked import Durations, TrackedPosterior as _Posterior, next_candidate
from .worker import SPECULATIVE, URGENT, Worker

__all__ = ["AnnotationSession", "AnswerUndone"]

log = logging.getLogger(__name__)
SHARED = "*"


class AnswerUndone(Conflict):
    """A repeated ``answer_id`` whose answer was undone (HTTP 409, with ``undone_at``)."""

    def __init__(self, undone_at: str):
        super().__init__(f"this answer_id's answer was undone at {undone_at}; nothing was stored — "
                         "answer the current query with a new answer_id")
        self.undone_at = undone_at


class AnnotationSession:
    """See the module docstring. ``store=None`` keeps the answers in a temporary file;
    ``engine`` reuses the compiled steps of another session with the same config;
    ``on_media(segments, rank)`` hears the segments about to be shown (rank 0: the query
    shown now; 1 + k: the query after the k-th likeliest answer), to render them early;
    ``adopt_option_defaults`` / ``adopt_selection``: an existing store goes on with its own
    option defaults / selection rule (:func:`~prefekf.app.binding.claim_store`), for a
    caller that did not choose them."""

    def __init__(self, config: RunConfig, store: str | os.PathLike | None = None, *, annotator: str = "default",
                 shared_posterior: bool = False, speculate: bool = True, dataset: TrajectoryDataset | None = None,
                 on_media: Callable[[list, int], None] | None = None, engine: Engine | None = None,
                 adopt_option_defaults: bool = True, adopt_selection: bool = True):
        self.config, self.default_annotator = config, check_annotator(annotator)
        self.shared, self.speculate, self._on_media = bool(shared_posterior), bool(speculate), on_media
        if engine is not None and dataset is not None and engine.task.dataset is not dataset:
            raise ValueError("engine: compiled for another dataset")
        dataset = engine.task.dataset if engine is not None else dataset
        ds = dataset if dataset is not None else load_dataset(config.task.dataset, seed=config.task.dataset_seed, require_rewards=False)
        self.dataset, self.fingerprint = ds, dataset_fingerprint(ds)
        claim = self._claim_store(store, adopt_option_defaults, adopt_selection)  # checked, nothing changed yet: a refusal leaves the files as they were
        config = self.config  # with an existing store's option defaults (see claim_store)
        try:
            if engine is not None and engine.config != config:
                raise ValueError("engine: compiled for another config (or the store's option defaults)")
            self.task = annotation_task(config, ds) if engine is None else engine.task
            self.engine = Engine(config, self.task) if engine is None else engine
            self.store = claim.open(self._meta())
        except BaseException:
            claim.release()
            raise
        try:
            self._cv = threading.Condition(threading.RLock())
            self._posteriors: dict[str, _Posterior] = {}
            #: transitions served by a finished speculation (hit), one still running at the answer (late), or computed
            self.speculation = {"hit": 0, "late": 0, "miss": 0}  # after it (miss); changed under the lock only
            self._timing = Durations()
            self.worker = Worker()
            for key in self.store.posteriors():
                self._posteriors[key] = self._rebuild(key)
        except BaseException:
            self.store.close()
            raise

    # -- opening
    def _meta(self, config: RunConfig | None = None) -> dict[str, str]:
        return store_meta(config or self.config, self.dataset, self.fingerprint, self.shared)

    def _claim_store(self, path: str | os.PathLike | None, adopt_option_defaults: bool, adopt_selection: bool) -> StoreClaim:
        if path is None:
            self._tmp = tempfile.TemporaryDirectory(prefix="prefekf-annotate-")
            path = Path(self._tmp.name) / "answers.db"
        claim, self.config = claim_store(path, self._meta, self.config, adopt_option_defaults=adopt_option_defaults,
                                         adopt_selection=adopt_selection)
        return claim

    def _rebuild(self, key: str, upto: int | None = None) -> _Posterior:
        """A posterior from its recorded answers (the store is the truth), those up to
        ``seq = upto`` if given."""
        rows = [r for r in self.store.rows(posterior=key) if upto is None or r["seq"] <= upto]
        pos = self.engine.replay([(r["phase"], r["pair_index"], r["label"]) for r in rows])
        curve = [(r["step"], r["test_loglik"]) for r in rows if r["test_loglik"] is not None]
        if pos.test_loglik is not None and (not curve or curve[-1][0] != pos.n):
            curve.append((pos.n, pos.test_loglik))
        post = _Posterior(key, pos, len(rows), curve)
        post.updates = sum(1 for r in rows if r["phase"] == "pool" and r["label"] is not None)
        return post

    def close(self) -> None:
        self.worker.close()
        self.store.close()
        if getattr(self, "_tmp", None) is not None:
            self._tmp.cleanup()

    def __enter__(self) -> "AnnotationSession":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    @property
    def total(self) -> int:
        """T = warm-up + budget: answers per posterior."""
        return self.engine.total

    def _annotator(self, annotator: str | None) -> str:
        return self.default_annotator if annotator is None else check_annotator(annotator)

    def _posterior(self, annotator: str) -> _Posterior:
        key = SHARED if self.shared else annotator
        post = self._posteriors.get(key)
        if post is None:
            post = self._posteriors[key] = _Posterior(key, self.engine.start(), 0, [])
            if post.pos.test_loglik is not None:
                post.curve.append((0, post.pos.test_loglik))
        return post

    def _wait_idle(self, post: _Posterior, deadline: float) -> None:
        while post.busy:
            if not self._cv.wait(max(0.0, deadline - time.monotonic())) and time.monotonic() >= deadline:
                raise QueryTimeout("the posterior is still being updated; ask again")
        if post.error is not None:
            raise RuntimeError(f"the posterior update failed: {post.error!r}") from post.error

    def _new_query(self, post: _Posterior, annotator: str, phase: str, index: int, cand) -> Query:
        qs = self.task.warmup if phase == "warmup" else self.task.pool
        a, b = segments_of(qs, index)
        n = post.committed
        coin = hashlib.sha256(f"{self.config.seed}/{annotator}/{n}/{phase}/{index}".encode()).digest()[0] & 1
        return Query(query_id=f"{annotator}.{n}.{phase[0]}{index}", annotator=annotator, posterior=post.key, step=n,
                     budget=self.total, phase=phase, index=int(index), a=a, b=b, left="a" if coin else "b",
                     score=None if cand is None else cand.score, prob=None if cand is None else cand.prob)

    def _candidate(self, post: _Posterior, annotator: str):
        """What to ask ``annotator`` next (:func:`~prefekf.app.tracked.next_candidate`);
        called with the lock held and no transition running."""
        return next_candidate(post, annotator, self.total, self.engine.num_warmup, self.task.pool.size)

    # -- the public API
    def next_query(self, annotator: str | None = None, *, timeout: float = 60.0) -> Query | None:
        """The query ``annotator`` is to answer (the same one until it is answered), or
        None when its posterior has all T answers. Blocks up to ``timeout`` seconds while
        it is computed (:class:`QueryTimeout` after that)."""
        annotator = self._annotator(annotator)
        deadline = time.monotonic() + timeout
        with self._cv:
            post = self._posterior(annotator)
            while True:
                self._wait_idle(post, deadline)
                q = post.pending.get(annotator)
                if q is not None:
                    if q.shown_at is None:
                        q = post.pending[annotator] = dataclasses.replace(q, shown_at=now_iso(), shown=time.monotonic())
                    return q
                c = self._candidate(post, annotator)
                if c[0] == "done":
                    return None
                if c[0] == "ask":
                    q = post.pending[annotator] = self._new_query(post, annotator, *c[1:])
                    self._speculate(post, q)
                    continue
                if c[0] == "compute":
                    post.busy += 1
                    self.worker.submit(URGENT, lambda b=post.pos, m=c[1]: self._requery(post, annotator, b, m))
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise QueryTimeout("no query is free yet (the shared budget's last queries are with other annotators)")
                self._cv.wait(min(remaining, 1.0))

    def answer(self, query_id: str, answer: str, *, annotator: str | None = None, answer_id: str | None = None) -> dict[str, Any]:
        """Record an answer to the current query and schedule the update; returns
        ``{"step": N, "done": N == T, "predicted_left": p | None}``. A repeated
        ``answer_id`` gets the original response; see :mod:`prefekf.app.records` for
        the errors."""
        annotator = self._annotator(annotator)
        if not isinstance(query_id, str) or not query_id:
            raise InvalidRequest("query_id: expected a non-empty string")
        if answer not in ("left", "right", "equal", "skip", "a", "b"):
            raise InvalidRequest("answer: expected one of left, right, equal, skip")
        answer_id = str(uuid.uuid4()) if answer_id is None else str(answer_id)
        sha = request_sha(query_id, answer, annotator)
        with self._cv:
            old = self.store.get(answer_id)
            if old is not None:
                if old["undone_at"] is not None:
                    raise AnswerUndone(old["undone_at"])
                if old["request_sha"] != sha:
                    raise Conflict("this answer_id was already used for another answer")
                self.store.acknowledge()  # in case the first attempt stored it but could not journal it
                return json.loads(old["response"])
            post = self._posterior(annotator)
            q = post.pending.get(annotator)
            if q is None or q.query_id != query_id:
                raise Conflict(f"the query_id given is not the current query of {annotator!r}"
                               + (f" (that is {q.query_id!r})" if q is not None else ""))
            canonical = canonical_answer(q, answer)
            label = label_of(canonical)
            if q.shown is not None:
                self._timing.observe("think_s", time.monotonic() - q.shown)
            n_after = post.committed + 1
            response = {"step": n_after, "done": n_after >= self.total, "predicted_left": q.predicted_left()}
            row = self._row(post, q, answer, canonical, label, n_after, answer_id, sha, response)
            seq = self.store.insert(row, acknowledge=False)  # committed before any update
            post.committed += 1
            post.updates += int(row["update_step"] is not None)
            del post.pending[annotator]
            chosen = post.spec.pop((q.query_id, label), None)
            if chosen is not None and chosen[1].running():
                chosen[1].finished_after_answer = True  # the worker finishes it before the transition runs
            for _, fut in post.spec.values():
                fut.cancel()
            post.spec.clear()
            post.busy += 1
            self.worker.submit(URGENT, lambda: self._apply(post, q, label, seq, chosen))
            self.store.acknowledge()  # journaled (fsync'd) before the response goes out
        return response

    def undo(self, annotator: str | None = None, *, timeout: float = 60.0) -> dict[str, Any]:
        """Undo ``annotator``'s last answer: its row keeps ``undone_at``, the posterior is
        rebuilt by replaying the remaining answers, and the pair may be asked again."""
        annotator = self._annotator(annotator)
        with self._cv:
            post = self._posterior(annotator)
            self._wait_idle(post, time.monotonic() + timeout)
            rows = self.store.rows(posterior=post.key)
            mine = [r for r in rows if r["annotator"] == annotator]
            if not mine:
                raise Conflict(f"{annotator!r} has no answer to undo")
            last = mine[-1]
            if last["phase"] == "warmup" and any(r["phase"] == "pool" for r in rows):
                raise Conflict("the warm-up is complete; its answers can no longer be undone")
            self.store.mark_undone(last["seq"], acknowledge=False)
            post.committed -= 1
            post.updates -= int(last["phase"] == "pool" and last["label"] is not None)
            upto = max(r["seq"] for r in rows)
            for _, fut in post.spec.values():
                fut.cancel()
            post.spec.clear()
            post.pending.pop(annotator, None)
            post.busy += 1
            self.worker.submit(URGENT, lambda: self._replace_posterior(post, upto))
            self.store.acknowledge()
            return {"step": post.committed, "undone": last["query_id"]}

    def state(self, annotator: str | None = None, *, timeout: float = 60.0, wait: float | None = None) -> dict[str, Any]:
        """Progress, the latest test log-likelihood (None without test labels), the curve
        and the posterior digest, once pending updates are applied — or, with ``wait``,
        after at most ``wait`` seconds, with the last applied posterior (``updating``
        true: a progress poll never stalls behind a running transition)."""
        annotator = self._annotator(annotator)
        with self._cv:
            post = self._posterior(annotator)
            try:
                self._wait_idle(post, time.monotonic() + (timeout if wait is None else wait))
            except QueryTimeout:
                if wait is None:
                    raise
            pos = post.pos
            own = post.committed if not self.shared else len(self.store.rows(posterior=post.key, annotator=annotator))
            return {"annotator": annotator, "num_answers": post.committed, "own_answers": own, "budget": self.total,
                    "warmup": self.engine.num_warmup, "labels_budget": self.engine.budget, "done": post.committed >= self.total,
                    "phase": "pool" if pos.ready else "warmup", "test_loglik": pos.test_loglik,
                    "curve": [[n, v] for n, v in post.curve], "posterior_digest": post.digest(),
                    "updating": bool(post.busy), "shared_posterior": self.shared, "has_test_labels": self.engine.has_labels,
                    "method": self.config.method.name, "acquisition": self.config.acquisition.name,
                    "dataset": self.dataset.name}

    def oracle_answer(self, query: Query) -> str:
        """The synthetic annotator's answer to ``query`` ('a' or 'b'); ValueError when the
        dataset has no rewards (no synthetic annotator)."""
        y = self.engine.oracle_label(query.phase, query.index)
        if y is None:
            raise InvalidRequest(f"{self.dataset.name}: no rewards, so no synthetic annotator (autopilot) for it")
        return "a" if y >= 0.5 else "b"

    def belief(self, annotator: str | None = None) -> Any:
        """The current posterior state of ``annotator``'s posterior (None in the warm-up)."""
        with self._cv:
            post = self._posterior(self._annotator(annotator))
            self._wait_idle(post, time.monotonic() + 60.0)
            return post.pos.belief

    # -- the worker's jobs
    def _row(self, post, q: Query, answer, canonical, label, n_after, answer_id, sha, response) -> dict[str, Any]:
        u = post.updates + 1 if (q.phase == "pool" and label is not None) else None
        return {"answer_id": answer_id, "annotator": q.annotator, "posterior": post.key, "query_id": q.query_id, "phase": q.phase,
                "pair_index": q.index, "a_traj": q.a.traj, "a_start": q.a.start, "a_len": q.a.length, "b_traj": q.b.traj,
                "b_start": q.b.start, "b_len": q.b.length, "left_slot": q.left, "answer": canonical, "screen_answer": answer,
                "label": label, "step": n_after, "update_step": u, "acq_score": q.score, "pred_prob": q.prob,
                "shown_at": q.shown_at or now_iso(), "answered_at": now_iso(), "undone_at": None, "test_loglik": None,
                "request_sha": sha, "response": json.dumps(response), "dataset_fingerprint": self.fingerprint,
                "config": self.store.meta["config"]}

    def _apply(self, post: _Posterior, q: Query, label, seq: int, chosen) -> None:
        """Worker thread: the transition a committed answer needs, its test log-likelihood
        into the store, then the result published. Only :meth:`_publish` changes the
        posterior's bookkeeping, and it holds the lock; the transition reads the position
        under the lock and computes outside it."""
        try:
            new, outcome = self._transition(post, q, label, chosen)
            self.store.set_test_loglik(seq, new.test_loglik)  # the store serialises its own writes
            self._publish(post, q, new, outcome)
        except BaseException as e:
            self._failed(post, e)

    def _transition(self, post: _Posterior, q: Query, label, chosen) -> tuple[Position, str | None]:
        """The position after the answer: the finished speculation for this answer if there
        is one (``"hit"``, or ``"late"`` when it was still running as the answer came), else
        computed now (``"miss"``; None when no speculation was made)."""
        with self._cv:
            base = post.pos
        fut = chosen[1] if chosen is not None and chosen[0] is base else None
        if fut is not None and fut.done() and not fut.cancelled() and fut.exception() is None and fut.result() is not None:
            return fut.result(), "late" if getattr(fut, "finished_after_answer", False) else "hit"
        if fut is not None:
            fut.cancel()
        t0 = time.monotonic()
        new, _ = self.engine.advance(base, q.phase, q.index, label)
        if q.phase == "pool":
            self._timing.observe("transition_s", time.monotonic() - t0)
        return new, "miss" if chosen is not None else None

    def _publish(self, post: _Posterior, q: Query, new: Position, outcome: str | None) -> None:
        """Under the lock: the new position and curve point, the speculation count, and the
        annotator's next query once no transition is pending."""
        with self._cv:
            if outcome is not None:
                self.speculation[outcome] += 1
            post.pos = new
            if new.test_loglik is not None:
                post.curve.append((new.n, new.test_loglik))
            post.busy -= 1
            if not post.busy and q.annotator not in post.pending:
                c = self._candidate(post, q.annotator)
                if c[0] == "ask":
                    nq = post.pending[q.annotator] = self._new_query(post, q.annotator, *c[1:])
                    self._speculate(post, nq)
            self._cv.notify_all()

    def _requery(self, post: _Posterior, annotator: str, base: Position, mask: np.ndarray) -> None:
        try:
            new = self.engine.evaluated(base, exclude=mask)
            with self._cv:
                post.busy -= 1
                busy = {q.index for a, q in post.pending.items() if a != annotator and q.phase == "pool"}
                if post.pos is base and annotator not in post.pending and new.nxt is not None and new.nxt.index not in busy:
                    post.pending[annotator] = self._new_query(post, annotator, "pool", new.nxt.index, new.nxt)
                self._cv.notify_all()
        except BaseException as e:
            self._failed(post, e)

    def _replace_posterior(self, post: _Posterior, upto: int) -> None:
        try:
            fresh = self._rebuild(post.key, upto)
            with self._cv:
                post.pos, post.curve = fresh.pos, fresh.curve
                post.busy -= 1
                self._cv.notify_all()
        except BaseException as e:
            self._failed(post, e)

    def _failed(self, post: _Posterior, e: BaseException) -> None:
        log.error("posterior %s: update failed: %r", post.key, e)
        with self._cv:
            post.error = e
            post.busy = max(0, post.busy - 1)
            self._cv.notify_all()

    def _speculate(self, post: _Posterior, q: Query) -> None:
        """Queue the positions after each answer ``q`` may get, most likely first.

        A running job cannot be stopped, and one still running when the answer arrives
        delays it; so a speculation after the first starts only if it is expected to end
        before the person answers (running means of the time a transition takes and of
        the time people take to answer)."""
        if self._on_media is not None:
            self._on_media([q.left_segment, q.right_segment], 0)
        base = post.pos
        last_warmup = q.phase == "warmup" and len(base.warm) == self.engine.num_warmup - 1
        if not self.speculate or (q.phase == "warmup" and not last_warmup) or post.committed + 1 >= self.total:
            return
        created = time.monotonic()
        first = 1.0 if (q.prob is None or q.prob >= 0.5) else 0.0
        for rank, y in enumerate((first, 1.0 - first, 0.5, None)):
            def job(y=y, rank=rank):
                t0 = time.monotonic()
                if rank and t0 - created + self._timing["transition_s"] > self._timing["think_s"]:
                    return None  # it would most likely still run when the answer comes
                new, _ = self.engine.advance(base, q.phase, q.index, y)
                self._timing.observe("transition_s", time.monotonic() - t0)
                if self._on_media is not None and new.nxt is not None:
                    self._on_media(list(segments_of(self.task.pool, new.nxt.index)), 1 + rank)
                return new
            post.spec[(q.query_id, y)] = (base, self.worker.submit(SPECULATIVE + rank, job))
