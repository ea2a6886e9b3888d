"""The annotation app: a person answers preference queries in the browser while the
posterior learns after every answer (``prefekf annotate``).

Layers: :class:`AnnotationSession` (the loop as a library object, over
:class:`~prefekf.app.engine.Engine`, which drives the step functions of
:mod:`prefekf.learning.loop`), :class:`AnswerStore` (SQLite), :class:`Media` (videos or plots),
:func:`create_app` (FastAPI, thin), exports and :func:`replay_labels` (answers → run
directory). See docs/annotate.md.
"""

from .autopilot import autopilot, start_autopilot
from .engine import Engine, Position, posterior_digest
from .export import EXPORT_FORMATS, export_labels, read_labels
from .media import Media
from .records import Conflict, InvalidRequest, Query, QueryTimeout, Segment, SessionError
from .replay import replay_labels
from .server import create_app
from .session import AnnotationSession
from .store import AnswerStore, StoreError

__all__ = [
    "AnnotationSession", "AnswerStore", "Conflict", "EXPORT_FORMATS", "Engine", "InvalidRequest", "Media", "Position",
    "Query", "QueryTimeout", "Segment", "SessionError", "StoreError", "autopilot", "create_app", "export_labels",
    "posterior_digest", "read_labels", "replay_labels", "start_autopilot",
]
