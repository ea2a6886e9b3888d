"""The body cap and the redirect over a real socket (uvicorn in a thread): a 6 MB body is
refused at once while other requests go on, a chunked 10 MB body is refused as soon as
it passes the cap, ``GET //evil.example/?token=…`` stays on this server."""

from __future__ import annotations

import threading
import time

import httpx
import pytest

from prefekf.app import AnnotationSession, Media, create_app

from apphelpers import ThreadServer
from rawhttp import request

TOKEN = "limits-token-1234"
AUTH = [(b"Authorization", f"Bearer {TOKEN}".encode())]
JSON = [(b"Content-Type", b"application/json")]


@pytest.fixture(scope="module")
def server(tmp_path_factory, tiny_config, tiny_engine):
    s = AnnotationSession(tiny_config, tmp_path_factory.mktemp("limits") / "l.db", engine=tiny_engine, annotator="ann")
    with ThreadServer(create_app(s, Media(s.dataset, s.fingerprint, render=False), token=TOKEN)) as srv:
        srv.session = s
        yield srv
    s.close()


def _poll_state(port: int, stop: threading.Event, ready: threading.Event, waits: list[float]) -> None:
    with httpx.Client(base_url=f"http://127.0.0.1:{port}", headers={"Authorization": f"Bearer {TOKEN}"}, timeout=30) as c:
        # The client's first request also opens its connection; in one loaded 2-core CI run it was
        # the only slow one (0.76 s, the rest 2-3 ms), so timing starts on the open connection.
        assert c.get("/api/state").status_code == 200
        ready.set()
        while not stop.is_set():
            t0 = time.monotonic()
            assert c.get("/api/state").status_code == 200
            waits.append(time.monotonic() - t0)
            time.sleep(0.02)


def test_a_6_mb_body_is_refused_at_once_and_blocks_nothing(server):
    stop, ready, waits = threading.Event(), threading.Event(), []
    poller = threading.Thread(target=_poll_state, args=(server.port, stop, ready, waits))
    poller.start()
    try:
        assert ready.wait(60)
        time.sleep(0.2)
        body = b'{"query_id": "' + b"x" * 6_000_000 + b'", "answer": "left", "answer_id": "abcdefgh-1234"}'
        r = request(server.port, b"POST", b"/api/answer", AUTH + JSON, body)
        assert r.status == 413 and r.elapsed < 1.0 and len(r.body) < 200, (r.status, r.elapsed)
        r = request(server.port, b"POST", b"/api/answer", AUTH + JSON, body, chunked=True)
        assert r.status == 413 and r.elapsed < 2.0
        time.sleep(0.2)
    finally:
        stop.set()
        poller.join(30)
    assert waits and max(waits) < 0.5, max(waits)
    assert server.session.store.rows(include_undone=True) == []


def test_a_chunked_body_is_refused_as_soon_as_it_passes_the_cap(server):
    body = b" " * 10_000_000
    r = request(server.port, b"POST", b"/api/answer", AUTH + JSON, body, chunked=True, piece=16 * 1024, pause=0.002)
    assert r.status == 413
    assert r.body_sent < 1_000_000, r.body_sent  # answered long before the 10 MB were through (it would take > 1 s)
    declared = request(server.port, b"POST", b"/api/answer", AUTH + JSON + [(b"Content-Length", b"10000000")])
    assert declared.status == 413 and declared.body_sent == 0  # refused on the header alone
    assert server.session.store.rows(include_undone=True) == []


def test_the_token_redirect_stays_local_over_the_wire(server):
    for target in (b"//evil.example/?token=" + TOKEN.encode(), b"/\\evil.example?token=" + TOKEN.encode(),
                   b"/%2F%2Fevil?token=" + TOKEN.encode(), b"/%09/evil.example?token=" + TOKEN.encode()):
        r = request(server.port, b"GET", target)
        loc = r.headers.get(b"location", b"")
        assert r.status == 303 and loc.startswith(b"/") and not loc.startswith((b"//", b"/\\")), (target, loc)


def test_non_ascii_header_bytes_are_401_over_the_wire(server):
    for header in ((b"Authorization", b"Bearer \xc3\xa9"), (b"Authorization", b"Bearer \xff" + TOKEN.encode()),
                   (b"Cookie", b"prefekf_token=\xc3\xa9"), (b"Cookie", b"prefekf_token=\xe9; x=\xff")):
        r = request(server.port, b"GET", b"/api/state", [header])
        assert r.status == 401, (header, r.status, r.body)
    assert request(server.port, b"GET", b"/api/state?token=%C3%A9").status == 401
