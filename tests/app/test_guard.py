"""One request cannot crash the server or make it say what it was sent: body cap, no
echoed input, credentials outside printable ASCII, redirects that stay local, the replay
of an undone answer, and a state poll that never waits behind a transition."""

from __future__ import annotations

import json
import time
import uuid
from urllib.parse import quote, urlsplit

import pytest
from fastapi.testclient import TestClient

from prefekf.app import Media, create_app
from prefekf.app.guard import MAX_BODY, ServeError, check_token, local_target

from apphelpers import SlowEngine, answer_all

TOKEN = "s3cret-token"


@pytest.fixture
def client(make_session):
    s = make_session()
    with TestClient(create_app(s, Media(s.dataset, s.fingerprint, render=False))) as c:
        c.session = s
        yield c


def _rows(c) -> int:
    return len(c.session.store.rows(include_undone=True))


def _answer_body(c, **kw) -> dict:
    q = c.get("/api/query").json()
    return {"query_id": q["query_id"], "answer": "left", "answer_id": str(uuid.uuid4()), "annotator": "ann", **kw}


# -- item: body cap and errors that never echo the input
def test_a_body_over_the_cap_is_413_before_parsing(client):
    body = _answer_body(client)
    text = json.dumps(body)
    pad = lambda n: text[:-1] + ', "x": "' + "y" * (n - len(text) - 9) + '"}'  # noqa: E731  a body of n bytes
    at_cap, over = pad(MAX_BODY), pad(MAX_BODY + 1)
    assert len(at_cap.encode()) == MAX_BODY and len(over.encode()) == MAX_BODY + 1
    r = client.post("/api/answer", content=at_cap, headers={"content-type": "application/json"})
    assert r.status_code == 422  # parsed: an unknown field
    t0 = time.monotonic()
    r = client.post("/api/answer", content=b"[" * 6_000_000, headers={"content-type": "application/json"})
    assert r.status_code == 413 and time.monotonic() - t0 < 2.0 and len(r.content) < 200
    r = client.post("/api/answer", content=over, headers={"content-type": "application/json"})
    assert r.status_code == 413 and "65536" in r.json()["detail"]

    def stream():  # no Content-Length: counted as it arrives
        for _ in range(20):
            yield b" " * 8192

    assert client.post("/api/answer", content=stream(), headers={"content-type": "application/json"}).status_code == 413
    assert _rows(client) == 0
    assert client.post("/api/answer", json=body).status_code == 200 and _rows(client) == 1


@pytest.mark.parametrize("field, value", [
    ("query_id", "ZQXJ" * 15000),          # too long
    ("answer", "ZQXJ-sideways-é"),         # not an answer
    ("answer_id", "ZQXJ has spaces ü"),    # not an id
    ("annotator", "ZQXJ/../é"),            # not an annotator id
    ("ZQXJ-unknown-ключ", 1),               # an unknown field (its name is input too)
])
def test_validation_errors_name_the_field_not_the_value(client, field, value):
    body = {**_answer_body(client), field: value}
    r = client.post("/api/answer", json=body)
    assert r.status_code == 422
    assert "ZQXJ" not in r.text and len(r.content) < 1000
    detail = r.json()["detail"]
    assert detail.startswith("invalid request: ") and ("(unknown field)" in detail if field.startswith("ZQXJ") else field in detail)
    assert _rows(client) == 0


def test_conflicts_and_404s_do_not_echo_either(client):
    body = _answer_body(client, query_id="ZQXJ-not-a-query-é")
    r = client.post("/api/answer", json=body)
    assert r.status_code == 409 and "ZQXJ" not in r.text and "not the current query of 'ann'" in r.text
    r = client.get("/media/ZQXJ-" + "9" * 3000 + ".json")
    assert r.status_code == 404 and "ZQXJ" not in r.text
    r = client.get("/api/export", params={"format": "ZQXJ"})
    assert r.status_code == 422 and "ZQXJ" not in r.text


# -- item: credentials outside printable ASCII
def test_non_ascii_credentials_are_401_not_500(make_session):
    s = make_session()
    with TestClient(create_app(s, Media(s.dataset, s.fingerprint, render=False), token=TOKEN)) as c:
        assert c.get("/api/state?token=%C3%A9").status_code == 401
        assert c.get("/api/state?token=%FF%FE").status_code == 401
        assert c.get("/?token=" + quote("tökén")).status_code == 401
        for header in ({"cookie": "prefekf_token=é".encode()}, {"cookie": b"prefekf_token=\xff\xfe"},
                       {"authorization": "Bearer é".encode()}, {"authorization": b"Bearer \xe9\x00"},
                       {"authorization": ("Bearer " + TOKEN + "é").encode()}):
            assert c.get("/api/state", headers=header).status_code == 401, header
        assert c.get("/api/state", headers={"authorization": f"Bearer {TOKEN}"}).status_code == 200


def test_a_token_with_punctuation_works_in_the_url_the_cookie_and_the_header(make_session):
    token = 'a;b"c\\d&e#f%g+h?i=j,k/l'
    s = make_session()
    with TestClient(create_app(s, Media(s.dataset, s.fingerprint, render=False), token=token)) as c:
        assert c.get("/api/state").status_code == 401
        assert c.get("/api/state", headers={"authorization": f"Bearer {token}"}).status_code == 200
        r = c.get("/?token=" + quote(token, safe=""), follow_redirects=False)
        assert r.status_code == 303 and r.headers["location"] == "/"
        assert c.get("/api/state").status_code == 200  # the cookie came back as it was set


@pytest.mark.parametrize("token", ["tökén-tökén", "has a space", "tab\there-x", "short", "x" * 257, "nul\x00char-x"])
def test_unusable_tokens_are_refused_without_echo(token):
    with pytest.raises(ServeError, match="--token") as e:
        check_token(token)
    assert token not in str(e.value) and "\n" not in str(e.value)


# -- item: redirects after the token exchange stay on this server
@pytest.mark.parametrize("path, expected", [
    ("//evil.example/", "/evil.example/"),
    ("/\\evil.example", "/evil.example"),
    ("/\\/evil.example", "/evil.example"),
    ("///evil.example/x", "/evil.example/x"),
    ("/%2F%2Fevil", "/evil"),
    ("/%5C%5Cevil", "/evil"),
    ("/%09/evil.example", "/%09/evil.example"),
    ("/static/app.js", "/static/app.js"),
])
def test_the_token_redirect_goes_to_a_local_path(make_session, path, expected):
    s = make_session()
    with TestClient(create_app(s, Media(s.dataset, s.fingerprint, render=False), token=TOKEN)) as c:
        r = c.get(f"http://testserver{path}?token={TOKEN}&annotator=ann", follow_redirects=False)
        assert r.status_code == 303, r.text
        loc = r.headers["location"]
        parts = urlsplit(loc)
        assert loc.startswith("/") and not loc.startswith(("//", "/\\")) and not parts.scheme and not parts.netloc
        assert parts.path == expected and parts.query == "annotator=ann"


def test_local_target_keeps_plain_paths_and_encodes_the_rest():
    assert local_target("/") == "/"
    assert local_target("/a b/é", [("annotator", "x&y")]) == "/a%20b/%C3%A9?annotator=x%26y"
    for nasty in ("//a", "\\\\a", "/\\a", "////", "\t//a", "/?//a", "/#//a", "/http://a"):
        t = local_target(nasty)
        assert t.startswith("/") and not t.startswith("//") and not urlsplit(t).netloc, (nasty, t)


# -- item: replaying an undone answer
def test_replaying_an_undone_answer_is_409_naming_when(client):
    body = _answer_body(client)
    assert client.post("/api/answer", json=body).status_code == 200
    assert client.post("/api/undo", json={"annotator": "ann"}).status_code == 200
    undone_at = client.session.store.rows(include_undone=True)[0]["undone_at"]
    r = client.post("/api/answer", json=body)
    assert r.status_code == 409 and r.json()["undone_at"] == undone_at and f"was undone at {undone_at}" in r.json()["detail"]
    assert _rows(client) == 1 and client.get("/api/state").json()["num_answers"] == 0
    q = client.get("/api/query").json()
    assert q["query_id"] == body["query_id"]  # the pair is asked again, as after any undo
    assert client.post("/api/answer", json={**body, "answer_id": str(uuid.uuid4())}).status_code == 200


def test_replaying_an_undone_answer_in_python_is_a_conflict(make_session):
    from prefekf.app import Conflict

    s = make_session()
    q = s.next_query()
    s.answer(q.query_id, "left", answer_id="aaaaaaaa-0001")
    s.undo()
    with pytest.raises(Conflict, match="was undone at"):
        s.answer(q.query_id, "left", answer_id="aaaaaaaa-0001")
    assert len(s.store.rows(include_undone=True)) == 1 and s.state()["num_answers"] == 0


# -- the state poll during a running transition
def test_state_answers_with_the_last_applied_posterior_while_an_update_runs(tmp_path, tiny_config, tiny_engine):
    from prefekf.app import AnnotationSession

    with AnnotationSession(tiny_config, tmp_path / "slow.db", engine=SlowEngine(tiny_engine, 2.0), annotator="ann") as s:
        q = s.next_query()
        s.answer(q.query_id, "left")
        t0 = time.monotonic()
        st = s.state(wait=0.2)
        assert time.monotonic() - t0 < 1.0 and st["updating"] is True and st["num_answers"] == 1
        st = s.state()  # the library call waits for the update, as before
        assert st["updating"] is False and st["num_answers"] == 1
    with AnnotationSession(tiny_config, tmp_path / "fast.db", engine=tiny_engine, annotator="ann") as s:
        answer_all(s, ["left"])
        assert s.state(wait=1.0)["updating"] is False
