"""The JSON API with FastAPI's TestClient: the happy path, and every refusal, each
leaving the store unchanged."""

from __future__ import annotations

import json
import re
import uuid

import pytest
from fastapi.testclient import TestClient

from prefekf.app import Media, create_app
from prefekf.app.server import access_token


@pytest.fixture
def client(make_session):
    s = make_session()
    media = Media(s.dataset, s.fingerprint, render=False)
    with TestClient(create_app(s, media)) as c:
        c.session = s
        yield c


def _answer(c, q, answer="left", **kw):
    body = {"query_id": q["query_id"], "answer": answer, "answer_id": str(uuid.uuid4()), "annotator": "ann", **kw}
    return c.post("/api/answer", json=body)


def _rows(c):
    return len(c.session.store.rows(include_undone=True))


def test_page_has_the_hooks_and_no_foreign_resources(client):
    r = client.get("/")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/html")
    page = r.text
    for a in ("left", "right", "equal", "skip"):
        assert f'data-answer="{a}"' in page
    assert re.search(r'data-testid="progress"[^>]*>0 / 50<', page)
    assert not re.search(r'(src|href)="(https?:)?//', page)  # nothing from elsewhere
    boot = json.loads(re.search(r'<script type="application/json" id="boot">(.*?)</script>', page, re.S).group(1))
    assert boot["annotator"] == "ann" and boot["budget"] == 50
    js = client.get("/static/app.js")
    assert js.status_code == 200 and "segment-${side}" in js.text and "http" not in js.text.replace("https?", "")
    assert client.get("/static/app.css").status_code == 200


def test_query_answer_state_until_done(client):
    q = client.get("/api/query").json()
    assert q["done"] is False and q["step"] == 0 and q["budget"] == 50 and q["phase"] == "warmup"
    assert set(q["media"]) == {"left", "right"} and "prob" not in json.dumps(q)  # no prediction before the answer
    plot = client.get(q["media"]["left"]).json()
    assert plot["length"] == 10 and len(plot["values"]) == 4 and len(plot["values"][0]) == 10
    for i in range(50):
        r = _answer(client, q, "right" if i % 3 else "left")
        assert r.status_code == 200, r.text
        assert r.json()["step"] == i + 1 and r.json()["done"] == (i == 49)
        if i >= 4:
            assert 0.0 <= r.json()["predicted_left"] <= 1.0
        q = client.get("/api/query").json()
    assert q == {"done": True, "step": 50, "budget": 50}
    st = client.get("/api/state").json()
    assert st["num_answers"] == 50 and st["done"] and isinstance(st["test_loglik"], float)
    assert len(st["curve"]) == 47 and re.fullmatch(r"[0-9a-f]{64}", st["posterior_digest"])
    n = _rows(client)
    assert _answer(client, {"query_id": "ann.50.p0"}).status_code == 409
    assert _rows(client) == n
    lines = client.get("/api/export?format=jsonl").text.splitlines()
    assert len(lines) == 50 and json.loads(lines[0])["config"]["budget"] == 46
    csv_text = client.get("/api/export", params={"format": "csv", "annotator": "ann"}).text
    assert csv_text.splitlines()[0].startswith("answer_id,annotator,posterior,query_id") and len(csv_text.splitlines()) == 51


@pytest.mark.parametrize("body", [
    "not json",
    {"query_id": "QID", "answer": "left"},                                        # no answer_id
    {"query_id": "QID", "answer": "up", "answer_id": "abcdef123456"},             # unknown answer
    {"query_id": "QID", "answer": "left", "answer_id": "abcdef123456", "x": 1},   # unknown field
    {"query_id": "QID", "answer": "left", "answer_id": "abcdef123456", "annotator": "a b"},
    {"query_id": "QID", "answer": "left", "answer_id": "no spaces please"},
    {"query_id": "", "answer": "left", "answer_id": "abcdef123456"},
])
def test_malformed_answers_are_422_and_store_nothing(client, body):
    q = client.get("/api/query").json()
    if isinstance(body, dict):
        body = {k: (q["query_id"] if v == "QID" else v) for k, v in body.items()}
        r = client.post("/api/answer", json=body)
    else:
        r = client.post("/api/answer", content=body, headers={"content-type": "application/json"})
    assert r.status_code == 422, r.text
    assert _rows(client) == 0
    assert client.get("/api/query").json()["query_id"] == q["query_id"]


def test_conflicts_are_409_and_repeats_are_acknowledged_once(client):
    q = client.get("/api/query").json()
    body = {"query_id": q["query_id"], "answer": "left", "answer_id": "aaaaaaaa-1111", "annotator": "ann"}
    first = client.post("/api/answer", json=body)
    assert first.status_code == 200
    again = client.post("/api/answer", json=body)
    assert again.status_code == 200 and again.json() == first.json()
    assert _rows(client) == 1
    assert client.post("/api/answer", json={**body, "answer": "right"}).status_code == 409  # same id, other body
    assert _answer(client, q).status_code == 409                                             # stale query id
    assert _answer(client, {"query_id": "nonsense"}).status_code == 409
    assert client.post("/api/undo", json={"annotator": "nobody"}).status_code == 409
    assert _rows(client) == 1
    assert client.get("/api/query", params={"annotator": "bad id!"}).status_code == 422
    assert client.get("/api/state", params={"annotator": "x" * 65}).status_code == 422
    assert client.get("/api/export", params={"format": "xml"}).status_code == 422


def test_undo_over_http(client):
    q = client.get("/api/query").json()
    _answer(client, q)
    r = client.post("/api/undo", json={"annotator": "ann"})
    assert r.status_code == 200 and r.json() == {"step": 0, "undone": q["query_id"]}
    assert client.get("/api/state").json()["num_answers"] == 0
    assert client.get("/api/query").json()["query_id"] == q["query_id"]
    assert client.post("/api/undo", json={}).status_code == 409  # nothing left to undo
    assert client.get("/api/export?format=jsonl").text == ""


def test_media_names_outside_the_dataset_are_404(client):
    for name in ("999999-10.json", "95-10.json", "0-0.json", "0-10.webm", "abc.json", "0-99999999.json"):
        assert client.get(f"/media/{name}").status_code == 404, name
    assert client.get("/media/0-10.json").status_code == 200


def test_token_is_required_then_remembered(make_session):
    s = make_session()
    with TestClient(create_app(s, Media(s.dataset, s.fingerprint, render=False), token="s3cret-token")) as c:
        assert c.get("/api/state").status_code == 401
        assert c.get("/").status_code == 401
        q_unauth = {"query_id": "ann.0.w0", "answer": "left", "answer_id": "bbbbbbbb-2222", "annotator": "ann"}
        assert c.post("/api/answer", json=q_unauth).status_code == 401
        assert c.get("/api/state", params={"token": "wrong"}).status_code == 401
        assert c.get("/api/state", headers={"Authorization": "Bearer s3cret-token"}).status_code == 200
        r = c.get("/?token=s3cret-token", follow_redirects=False)
        assert r.status_code == 303 and r.headers["location"] == "/" and "prefekf_token" in r.headers["set-cookie"]
        assert c.get("/api/state").status_code == 200  # the cookie now
        assert c.get("/api/query").json()["query_id"] == "ann.0.w0"
    assert len(s.store.rows(include_undone=True)) == 0


def test_binding_beyond_localhost_requires_a_token():
    assert access_token("127.0.0.1", None) == (None, None)
    assert access_token("localhost", "given-token") == ("given-token", None)
    token, warning = access_token("0.0.0.0", None)
    assert token and len(token) >= 20 and "unencrypted" in warning
    assert access_token("192.168.1.5", "mine-mine")[0] == "mine-mine"
