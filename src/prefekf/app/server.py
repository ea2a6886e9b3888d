"""The web app: a thin FastAPI layer over :class:`~prefekf.app.session.AnnotationSession`.

Routes (documented for clients in docs/annotate.md):

    GET  /                        the page (server-rendered; JavaScript and CSS from /static)
    GET  /api/query?annotator=ID  the current query (blocks ≤ 60 s while it is computed)
    POST /api/answer              {"query_id", "answer", "answer_id", "annotator"}
    POST /api/undo                {"annotator"}
    GET  /api/state?annotator=ID  progress, test log-likelihood, posterior digest
    GET  /api/export?format=jsonl|csv[&annotator=ID]
    GET  /media/<start>-<length>.webm|json   a segment's video or plot data

Session errors map to HTTP statuses: :class:`InvalidRequest` → 422, :class:`Conflict`
→ 409 (a replayed undone answer with its ``undone_at``), :class:`QueryTimeout` → 503, a
store that cannot journal → 503 (retry with the same ``answer_id``). With a token every
request needs it: ``?token=`` once (answered with a cookie), the cookie, or
``Authorization: Bearer``; else 401. Bodies over :data:`~prefekf.app.guard.MAX_BODY`
bytes → 413; error messages never echo the input (:mod:`prefekf.app.guard`).
"""


import html
import json
import secrets
from importlib import resources
from typing import Any, Literal, Optional

from ..common.extras import require
from .export import EXPORT_FORMATS, export_text
from .guard import BodyLimit, check_token, clip, describe_invalid, local_target, same_secret
from .media import Media
from .records import ANNOTATOR_PATTERN, Conflict, InvalidRequest, Query, QueryTimeout, SessionError
from .session import AnnotationSession, AnswerUndone
from .store import StoreError

__all__ = ["create_app", "query_json", "access_token", "LOCAL_HOSTS", "TOKEN_COOKIE", "STATE_WAIT_S"]

LOCAL_HOSTS = ("127.0.0.1", "localhost", "::1")
TOKEN_COOKIE = "prefekf_token"
_STATIC = resources.files("prefekf.app") / "static"
#: GET /api/state waits at most this long for a running update, then answers with the
#: last applied posterior (``"updating": true``).
STATE_WAIT_S = 1.0
#: names an error message may repeat (anything else in a location came from the client)
_FIELDS = frozenset({"body", "query", "path", "header", "cookie", "query_id", "answer", "answer_id", "annotator", "format", "name"})


def access_token(host: str, token: str | None) -> tuple[str | None, str | None]:
    """The token to require and a warning to print: on localhost none unless given; on any
    other address the given one or a generated one, and the warning that the traffic is
    unencrypted. ServeError for a token that cannot travel in a URL, cookie and header."""
    token = check_token(token)
    if host in LOCAL_HOSTS:
        return token, None
    return (token or secrets.token_urlsafe(18),
            f"serving on {host}: the traffic is unencrypted; beyond a trusted network put a TLS reverse proxy in front")


def query_json(session: AnnotationSession, media: Media | None, q: Query) -> dict[str, Any]:
    """The API's form of a query (no model prediction: it is shown after the answer)."""
    ext = media.ext if media is not None else "json"
    url = lambda s: f"/media/{s.start}-{s.length}.{ext}"  # noqa: E731
    return {"done": False, "query_id": q.query_id, "annotator": q.annotator, "step": q.step, "budget": q.budget,
            "phase": q.phase, "media_kind": media.kind if media is not None else "plot",
            "media": {"left": url(q.left_segment), "right": url(q.right_segment)},
            "segments": {"left": q.left_segment._asdict(), "right": q.right_segment._asdict()}}


def create_app(session: AnnotationSession, media: Media | None = None, *, token: str | None = None, title: str | None = None):
    """The FastAPI application serving ``session`` (and ``media``, if given)."""
    require("fastapi", "app", "prefekf annotate")
    from fastapi import FastAPI
    from fastapi.staticfiles import StaticFiles

    app = FastAPI(title="prefekf annotate", docs_url=None, redoc_url=None, openapi_url=None)
    _guard(app, check_token(token))
    _error_handlers(app)
    _api_routes(app, session, media)
    _page_route(app, session, media, title)
    app.mount("/static", StaticFiles(directory=str(_STATIC)), name="static")
    return app


def _bodies():
    """The request bodies of POST /api/answer and /api/undo (pydantic models)."""
    from pydantic import BaseModel, ConfigDict, Field

    class AnswerBody(BaseModel):
        model_config = ConfigDict(extra="forbid")
        query_id: str = Field(min_length=1, max_length=200)
        answer: Literal["left", "right", "equal", "skip"]
        answer_id: str = Field(min_length=8, max_length=64, pattern=r"^[A-Za-z0-9_-]+$")
        annotator: Optional[str] = Field(default=None, pattern=f"^{ANNOTATOR_PATTERN}$")

    class UndoBody(BaseModel):
        model_config = ConfigDict(extra="forbid")
        annotator: Optional[str] = Field(default=None, pattern=f"^{ANNOTATOR_PATTERN}$")

    return AnswerBody, UndoBody


def _guard(app: Any, token: str | None) -> None:
    """The access token (``?token=`` once, answered with a cookie and a redirect to a
    local path; then the cookie or ``Authorization: Bearer``) and, outermost, the body cap."""
    from fastapi import Request
    from fastapi.responses import JSONResponse, RedirectResponse

    @app.middleware("http")
    async def token_gate(request: Request, call_next):
        if token is None:
            return await call_next(request)
        if same_secret(request.query_params.get("token"), token):
            if request.method == "GET" and not request.url.path.startswith(("/api/", "/media/")):
                params = [(k, v) for k, v in request.query_params.multi_items() if k != "token"]
                # the decoded ASGI path: Starlette's request.url.path re-parses it (a tab vanishes, "/%09/x" → "//x")
                response = RedirectResponse(local_target(request.scope["path"], params), status_code=303)
            else:
                response = await call_next(request)
            response.set_cookie(TOKEN_COOKIE, token, httponly=True, samesite="strict")
            return response
        auth = request.headers.get("authorization", "")
        if same_secret(request.cookies.get(TOKEN_COOKIE), token) or (auth[:7] == "Bearer " and same_secret(auth[7:], token)):
            return await call_next(request)
        return JSONResponse({"detail": "access token required: open the URL printed by prefekf annotate (…?token=…)"},
                            status_code=401)

    app.add_middleware(BodyLimit)  # outermost: no body over the cap reaches anything else


def _error_handlers(app: Any) -> None:
    """Invalid input → 422 naming the field, never its value; session errors → 422 / 409 /
    503; a store that cannot take the answer → 503 (retry)."""
    from fastapi import Request
    from fastapi.exceptions import RequestValidationError
    from fastapi.responses import JSONResponse

    @app.exception_handler(RequestValidationError)
    async def invalid_request(request: Request, exc: RequestValidationError):
        return JSONResponse({"detail": describe_invalid(exc.errors(), _FIELDS)}, status_code=422)

    @app.exception_handler(SessionError)
    async def session_error(request: Request, exc: SessionError):
        status = 422 if isinstance(exc, InvalidRequest) else 409 if isinstance(exc, Conflict) else 503
        body: dict[str, Any] = {"detail": clip(exc, 500)}
        if isinstance(exc, AnswerUndone):
            body["undone_at"] = exc.undone_at
        return JSONResponse(body, status_code=status, headers={"Retry-After": "1"} if isinstance(exc, QueryTimeout) else None)

    @app.exception_handler(StoreError)
    async def store_error(request: Request, exc: StoreError):
        return JSONResponse({"detail": clip(exc, 500)}, status_code=503, headers={"Retry-After": "1"})


def _api_routes(app: Any, session: AnnotationSession, media: Media | None) -> None:
    """The JSON API and the media files (routes in the module docstring)."""
    from fastapi import Body, HTTPException, Query as Q
    from fastapi.responses import FileResponse, PlainTextResponse

    AnswerBody, UndoBody = _bodies()
    annotator_q = Q(None, pattern=f"^{ANNOTATOR_PATTERN}$")

    @app.get("/api/query")
    def get_query(annotator: Optional[str] = annotator_q):
        q = session.next_query(annotator, timeout=60.0)
        if q is None:
            st = session.state(annotator)
            return {"done": True, "step": st["num_answers"], "budget": st["budget"]}
        return query_json(session, media, q)

    @app.post("/api/answer")
    def post_answer(body: AnswerBody = Body(...)):
        return session.answer(body.query_id, body.answer, annotator=body.annotator, answer_id=body.answer_id)

    @app.post("/api/undo")
    def post_undo(body: Optional[UndoBody] = Body(None)):
        return session.undo(body.annotator if body is not None else None)

    @app.get("/api/state")
    def get_state(annotator: Optional[str] = annotator_q):
        return session.state(annotator, wait=STATE_WAIT_S)

    @app.get("/api/export")
    def get_export(format: str = Q("jsonl"), annotator: Optional[str] = annotator_q):
        if format not in ("jsonl", "csv"):
            raise HTTPException(422, "format: expected jsonl or csv")
        text = export_text(session.store.rows(annotator=annotator), format)
        return PlainTextResponse(text, media_type=EXPORT_FORMATS[format],
                                 headers={"Content-Disposition": f'attachment; filename="labels.{format}"'})

    @app.get("/media/{name}")
    def get_media(name: str):
        seg = media.parse(name) if media is not None else None
        if seg is None:
            raise HTTPException(404, "not a segment of this dataset")
        if media.ext == "json":  # plots and maze plots
            return media.plot(seg)
        return FileResponse(media.video(seg), media_type="video/webm", headers={"Cache-Control": "max-age=86400"})


def _page_route(app: Any, session: AnnotationSession, media: Media | None, title: str | None) -> None:
    """GET /: the page, server-rendered from static/index.html with the session's boot data."""
    from fastapi import Query as Q
    from fastapi.responses import HTMLResponse

    @app.get("/", response_class=HTMLResponse)
    def page(annotator: Optional[str] = Q(None, pattern=f"^{ANNOTATOR_PATTERN}$")):
        who = annotator or session.default_annotator
        boot = {"annotator": who, "budget": session.total, "warmup": session.engine.num_warmup,
                "media_kind": media.kind if media is not None else "plot", "shared": session.shared,
                "has_test_labels": session.engine.has_labels, "task_text": media.task_text if media is not None else ""}
        heading = title or f"{session.dataset.name}: which is better?"
        text = (_STATIC / "index.html").read_text()
        for key, value in {"title": html.escape(heading), "annotator": html.escape(who), "budget": str(session.total),
                           "method": html.escape(f"{session.config.method.name} / {session.config.acquisition.name}"),
                           "boot": json.dumps(boot).replace("</", "<\\/")}.items():
            text = text.replace("{{" + key + "}}", value)
        return HTMLResponse(text, headers={"Cache-Control": "no-store"})
