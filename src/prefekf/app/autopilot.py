"""The synthetic annotator answering a session (``prefekf annotate --autopilot``), for
demos, tests and the benchmark: it takes each query, waits ``think_s`` (a person
watching), and answers as the dataset's oracle does (the labels ``prefekf run`` uses), so
an autopilot session reaches the posterior of ``prefekf run`` with the same seed."""

from __future__ import annotations

import logging
import threading
from typing import Callable

from .records import QueryTimeout
from .session import AnnotationSession

__all__ = ["autopilot", "start_autopilot"]

log = logging.getLogger(__name__)


def autopilot(session: AnnotationSession, annotator: str | None = None, *, think_s: float = 1.0,
              stop: threading.Event | None = None, on_answer: Callable[[dict], None] | None = None) -> int:
    """Answer until the annotator's posterior has all T answers (or ``stop`` is set);
    returns the number of answers given."""
    stop = stop or threading.Event()
    n = 0
    while not stop.is_set():
        try:
            q = session.next_query(annotator)
        except QueryTimeout:
            continue
        if q is None:
            break
        if stop.wait(think_s):
            break
        res = session.answer(q.query_id, session.oracle_answer(q), annotator=annotator)
        n += 1
        if on_answer is not None:
            on_answer(res)
    return n


def start_autopilot(session: AnnotationSession, annotator: str | None = None, *, think_s: float = 1.0) -> tuple[threading.Thread, threading.Event]:
    """:func:`autopilot` in a daemon thread; set the returned event to stop it."""
    stop = threading.Event()

    def run() -> None:
        try:
            autopilot(session, annotator, think_s=think_s, stop=stop)
        except Exception:  # the server goes on; the log says why the autopilot stopped
            log.exception("autopilot stopped")

    t = threading.Thread(target=run, name="prefekf-autopilot", daemon=True)
    t.start()
    return t, stop
