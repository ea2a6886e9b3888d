"""What an :class:`~prefekf.app.session.AnnotationSession` keeps of one posterior, and what it asks next."""

from __future__ import annotations

import threading
from typing import Any

import numpy as np

from .engine import Position, posterior_digest
from .records import Query

__all__ = ["TrackedPosterior", "Durations", "next_candidate"]


class TrackedPosterior:
    """Mutable bookkeeping of one posterior: where it stands, the queries it has out, its
    speculative transitions (guarded by the session's condition)."""

    def __init__(self, key: str, pos: Position, committed: int, curve: list[tuple[int, float]]):
        self.key, self.pos, self.committed, self.curve = key, pos, committed, curve
        self.pending: dict[str, Query] = {}                       # annotator -> the query it is shown
        self.spec: dict[tuple[str, Any], tuple[Position, Any]] = {}  # (query_id, label) -> (base, future)
        self.busy = 0                                             # transitions queued or running
        self.updates = 0                                          # committed answers that update (pool, not skip)
        self.error: BaseException | None = None
        self._digest: tuple[Position | None, str | None] = (None, None)

    def digest(self) -> str | None:
        """:func:`posterior_digest` of the current position, computed once per position."""
        if self._digest[0] is not self.pos:
            self._digest = (self.pos, posterior_digest(self.pos.belief))
        return self._digest[1]


class Durations:
    """Running means of how long a transition takes and how long people take to answer
    (seconds, exponential with weight 0.3): what decides whether a speculation can finish
    before the answer comes. Request threads and the worker both record: one lock."""

    def __init__(self, transition_s: float = 0.0, think_s: float = 3.0, weight: float = 0.3):
        self._means = {"transition_s": transition_s, "think_s": think_s}
        self._weight, self._lock = weight, threading.Lock()

    def observe(self, name: str, value: float) -> None:
        with self._lock:
            self._means[name] = (1.0 - self._weight) * self._means[name] + self._weight * value

    def __getitem__(self, name: str) -> float:
        with self._lock:
            return self._means[name]


def next_candidate(post: TrackedPosterior, annotator: str, total: int, num_warmup: int, pool_size: int) -> tuple:
    """What to ask ``annotator`` next on ``post`` (T = ``total`` answers, the first
    ``num_warmup`` on the warm-up pairs): ("done",), ("wait",), ("compute", exclude mask
    [pool_size]) or ("ask", phase, index, candidate), with the other annotators' pending
    queries left out of what they may be asked."""
    pos, others = post.pos, [q for a, q in post.pending.items() if a != annotator]
    if post.committed >= total:
        return ("done",)
    if post.committed + len(others) >= total:
        return ("wait",)  # the last queries of a shared budget are out with others
    if len(pos.warm) < num_warmup:
        taken = {i for i, _ in pos.warm} | {q.index for q in others if q.phase == "warmup"}
        free = [i for i in range(num_warmup) if i not in taken]
        return ("ask", "warmup", free[0], None) if free else ("wait",)
    if pos.nxt is None:
        return ("done",)  # the pool is exhausted
    busy = {q.index for q in others if q.phase == "pool"}
    if pos.nxt.index not in busy:
        return ("ask", "pool", pos.nxt.index, pos.nxt)
    mask = np.zeros(pool_size, bool)
    mask[list(busy)] = True
    return ("compute", mask)
