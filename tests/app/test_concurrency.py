"""Four annotators answering at once over HTTP: every answer stored exactly once."""

from __future__ import annotations

import threading
import time
import uuid
from concurrent.futures import ThreadPoolExecutor

import httpx
import pytest

from prefekf.app import Media, create_app

from apphelpers import free_port


@pytest.fixture
def server(make_session):
    uvicorn = pytest.importorskip("uvicorn")
    s = make_session()
    port = free_port()
    srv = uvicorn.Server(uvicorn.Config(create_app(s, Media(s.dataset, s.fingerprint, render=False)), host="127.0.0.1",
                                        port=port, log_level="warning"))
    t = threading.Thread(target=srv.run, daemon=True)
    t.start()
    while not srv.started:
        time.sleep(0.05)
    yield s, f"http://127.0.0.1:{port}"
    srv.should_exit = True
    t.join(10)


def _annotate(base: str, who: str, n: int) -> list[str]:
    ids = []
    with httpx.Client(base_url=base, timeout=90) as c:
        for i in range(n):
            q = c.get("/api/query", params={"annotator": who}).json()
            assert q["done"] is False and q["step"] == i
            aid = str(uuid.uuid4())
            body = {"query_id": q["query_id"], "answer": ("left", "right", "equal", "skip")[i % 4] if i % 5 else "left",
                    "answer_id": aid, "annotator": who}
            r = c.post("/api/answer", json=body)
            assert r.status_code == 200, r.text
            if i % 7 == 0:  # a client retrying after a lost response: acknowledged, not stored twice
                assert c.post("/api/answer", json=body).json() == r.json()
            ids.append(aid)
        assert c.get("/api/query", params={"annotator": who}).json()["done"] is True
    return ids


def test_four_annotators_fifty_answers_each(server):
    session, base = server
    names = [f"annotator-{k}" for k in range(4)]
    with ThreadPoolExecutor(4) as pool:
        results = list(pool.map(lambda w: _annotate(base, w, 50), names))
    rows = session.store.rows(include_undone=True)
    assert len(rows) == 200
    assert len({r["answer_id"] for r in rows}) == 200 == len({a for ids in results for a in ids})
    for w in names:
        mine = [r for r in rows if r["annotator"] == w]
        assert [r["step"] for r in mine] == list(range(1, 51)) and all(r["posterior"] == w for r in mine)
        assert len({r["query_id"] for r in mine}) == 50
        st = session.state(w)
        assert st["num_answers"] == 50 and st["done"]
    assert len({session.state(w)["posterior_digest"] for w in names}) > 1  # four posteriors, not one
