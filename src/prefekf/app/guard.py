"""What keeps one request from stalling or crashing the server (docs/annotate.md, "JSON
API"): a cap on request bodies, credentials compared as bytes, redirects that stay on
this server, error messages that never echo the input, and a listening socket bound
before anything else starts.

- **Body cap** (:class:`BodyLimit`, :data:`MAX_BODY` bytes): a ``Content-Length`` over it
  is answered 413 before a byte of the body is read; a body without one (chunked) is
  counted as it streams and answered 413 as soon as it passes the cap. Only then does
  the application see the body, so nothing parses more than the cap.
- **Tokens** are 8–256 printable ASCII characters without spaces (:func:`check_token`);
  given credentials are compared as bytes, so any other text is simply wrong (401).
- **Redirects** after the token exchange go to a path on this server
  (:func:`local_target`): leading slashes and backslashes collapse to one ``/`` and the
  path is percent-encoded, so ``//evil.example/`` becomes ``/evil.example/``.
- **Errors** name the field and the rule, never the value, and are bounded
  (:func:`describe_invalid`, :func:`clip`).
"""

from __future__ import annotations

import json
import secrets
import socket
from typing import Any, Collection, Iterable, Sequence
from urllib.parse import quote, urlencode, urlsplit

__all__ = ["MAX_BODY", "BodyLimit", "ServeError", "check_token", "same_secret", "local_target", "describe_invalid", "clip",
           "bind_socket"]

#: Request bodies above this many bytes are refused with 413 (an answer is ~200 bytes).
MAX_BODY = 64 * 1024
_TOKEN_LENGTH = (8, 256)


class ServeError(ValueError):
    """The server cannot start as asked (a bad ``--token``, ``--host`` or ``--port``)."""


# -- credentials
def check_token(token: str | None) -> str | None:
    """``token`` if it is usable as an access token (it travels in a URL, a cookie and a
    header); ServeError saying what is wrong, never echoing it."""
    if token is None:
        return None
    lo, hi = _TOKEN_LENGTH
    if not all("!" <= c <= "~" for c in token):
        raise ServeError("--token: expected printable ASCII characters without spaces (A–Z a–z 0–9 and punctuation); "
                         "e.g. python -c 'import secrets; print(secrets.token_urlsafe(18))'")
    if not lo <= len(token) <= hi:
        raise ServeError(f"--token: expected {lo}–{hi} characters, got {len(token)}")
    return token


def same_secret(given: str | None, token: str) -> bool:
    """Constant-time comparison of a credential as received (any text) with the token."""
    if given is None:
        return False
    return secrets.compare_digest(given.encode("utf-8", "surrogateescape"), token.encode("ascii"))


# -- redirects
def local_target(path: str, params: Iterable[tuple[str, str]] = ()) -> str:
    """A Location on this server for ``path`` (decoded) and query ``params``: one leading
    ``/``, no scheme, no host, whatever the request looked like."""
    rest = path.lstrip("/\\")
    target = "/" + quote(rest, safe="/-._~!$&'()*+,;=:@")
    pairs = list(params)
    if pairs:
        target += "?" + urlencode(pairs)
    parts = urlsplit(target)
    if parts.scheme or parts.netloc or not target.startswith("/") or target.startswith("//"):
        return "/"
    return target


# -- error messages
def clip(text: Any, limit: int = 300) -> str:
    """``text`` as one bounded line."""
    s = " ".join(str(text).split())
    return s if len(s) <= limit else s[: limit - 1] + "…"


def describe_invalid(errors: Sequence[dict[str, Any]], fields: Collection[str], shown: int = 5) -> str:
    """Pydantic/FastAPI validation errors as one line: where and which rule, never the
    value (a location part that is not one of ``fields`` — an unknown key the client
    sent — is named only as such)."""
    parts = []
    for e in errors[:shown]:
        loc = ".".join(str(x) if isinstance(x, int) or x in fields else "(unknown field)" for x in e.get("loc", ()))
        parts.append(f"{loc}: {clip(e.get('msg', 'invalid'), 120)}")
    more = f" (and {len(errors) - shown} more)" if len(errors) > shown else ""
    return "invalid request: " + "; ".join(parts) + more


# -- the body cap
async def _send_413(send, limit: int) -> None:
    body = json.dumps({"detail": f"request body over {limit} bytes; the API's requests are small JSON objects"}).encode()
    await send({"type": "http.response.start", "status": 413,
                "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())]})
    await send({"type": "http.response.body", "body": body})


class BodyLimit:
    """ASGI middleware: read the request body (at most ``limit`` bytes) before the
    application runs; 413 as soon as a declared or streamed length passes ``limit``."""

    def __init__(self, app, limit: int = MAX_BODY):
        self.app, self.limit = app, limit

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        declared = dict(scope.get("headers") or ()).get(b"content-length")
        if declared is not None and (not declared.strip().isdigit() or int(declared) > self.limit):
            return await _send_413(send, self.limit)
        chunks, size = [], 0
        while True:
            message = await receive()
            if message["type"] != "http.request":
                return  # the client went away
            size += len(message.get("body", b""))
            if size > self.limit:
                return await _send_413(send, self.limit)
            chunks.append(message.get("body", b""))
            if not message.get("more_body", False):
                break
        body, given = b"".join(chunks), False

        async def replay():
            nonlocal given
            if not given:
                given = True
                return {"type": "http.request", "body": body, "more_body": False}
            return await receive()  # after the body: the disconnect, when it comes

        return await self.app(scope, replay, send)


# -- binding
def bind_socket(host: str, port: int) -> socket.socket:
    """A TCP socket bound to (host, port) and listening, or ServeError in one line. Done
    first, so that a port in use or an address of another machine is refused before
    the dataset is loaded or the store touched."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind((host, port))
        sock.listen(2048)
    except socket.gaierror as e:
        sock.close()
        raise ServeError(f"--host {host}: not an address ({e.strerror}); use e.g. 127.0.0.1 or 0.0.0.0") from None
    except (OSError, OverflowError) as e:
        sock.close()
        why = getattr(e, "strerror", None) or str(e)
        hint = {98: "another program listens there; choose another --port", 99: "not an address of this machine; choose another --host",
                13: "ports below 1024 need privileges; choose another --port"}.get(getattr(e, "errno", None), "")
        raise ServeError(f"cannot listen on {host}:{port} ({why}){'; ' + hint if hint else ''}") from None
    sock.set_inheritable(True)
    return sock
