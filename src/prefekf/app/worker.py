"""A single background thread running jobs by priority (lower first, then FIFO).

The session runs every computation of the step functions here: the transition a recorded
answer needs (priority :data:`URGENT`) and the speculative ones for the answers a person
may give next (:data:`SPECULATIVE` + rank). One thread, because one pass already uses
every core; JAX releases the GIL while it computes, so the server stays responsive. A job
that has not started can be cancelled; a running one finishes.
"""

from __future__ import annotations

import heapq
import itertools
import logging
import threading
from concurrent.futures import Future
from typing import Any, Callable

__all__ = ["Worker", "URGENT", "SPECULATIVE", "BACKGROUND"]

log = logging.getLogger(__name__)

URGENT = 0
SPECULATIVE = 10
BACKGROUND = 100


class Worker:
    """``submit(priority, fn) -> Future``; ``close()`` stops after the running job."""

    def __init__(self, name: str = "prefekf-worker"):
        self._heap: list[tuple[int, int, Future, Callable[[], Any]]] = []
        self._count = itertools.count()
        self._cv = threading.Condition()
        self._closed = False
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def submit(self, priority: int, fn: Callable[[], Any]) -> Future:
        fut: Future = Future()
        with self._cv:
            if self._closed:
                fut.cancel()
                return fut
            heapq.heappush(self._heap, (priority, next(self._count), fut, fn))
            self._cv.notify()
        return fut

    def pending(self) -> int:
        with self._cv:
            return sum(1 for _, _, f, _ in self._heap if not f.cancelled())

    def _run(self) -> None:
        while True:
            with self._cv:
                while not self._heap and not self._closed:
                    self._cv.wait()
                if self._closed and not self._heap:
                    return
                _, _, fut, fn = heapq.heappop(self._heap)
            if not fut.set_running_or_notify_cancel():
                continue
            try:
                fut.set_result(fn())
            except BaseException as e:  # reported to whoever waits on the future
                log.debug("worker job failed", exc_info=True)
                fut.set_exception(e)

    def close(self, wait: bool = True) -> None:
        with self._cv:
            self._closed = True
            for _, _, fut, _ in self._heap:
                fut.cancel()
            self._heap.clear()
            self._cv.notify_all()
        if wait and threading.current_thread() is not self._thread:
            self._thread.join(timeout=120)
