"""What an :class:`~prefekf.app.session.AnnotationSession` keeps of one posterior."""

from __future__ import annotations

from typing import Any

from .engine import Position, posterior_digest
from .records import Query

__all__ = ["TrackedPosterior"]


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
