"""SIGKILL while answers stream in: no acknowledged answer is lost, and the restarted
server continues from the stored ones."""

from __future__ import annotations

import json
import threading
import time
import uuid

import httpx
import pytest

from apphelpers import free_port, server_args, start_server

pytestmark = pytest.mark.slow


def test_sigkill_during_answers_loses_no_acknowledged_answer(cheetah_file, server_env, tmp_path):
    port = free_port()
    args = server_args(cheetah_file, tmp_path / "k.db", "--annotator", "k", "--no-render")
    env = server_env
    server = start_server(args, port, env)
    base = f"http://127.0.0.1:{port}"
    acknowledged: list[str] = []
    stop = threading.Event()

    def answer_fast():
        with httpx.Client(base_url=base, timeout=30) as c:
            while not stop.is_set():
                try:
                    q = c.get("/api/query").json()
                    if q.get("done"):
                        return
                    aid = str(uuid.uuid4())
                    r = c.post("/api/answer", json={"query_id": q["query_id"], "answer": "left", "answer_id": aid})
                    if r.status_code == 200:
                        acknowledged.append(aid)
                except httpx.HTTPError:
                    return  # the server is gone

    t = threading.Thread(target=answer_fast)
    try:
        t.start()
        while len(acknowledged) < 8 and t.is_alive():  # of 15
            time.sleep(0.005)
        server.kill()  # SIGKILL, most likely with a request in flight
        server.wait(30)
        stop.set()
        t.join(30)
        server = start_server(args, port, env)
        with httpx.Client(base_url=base, timeout=60) as c:
            stored = [json.loads(line)["answer_id"] for line in c.get("/api/export?format=jsonl").text.splitlines()]
            assert set(acknowledged) <= set(stored) and len(stored) - len(acknowledged) <= 1
            st = c.get("/api/state").json()
            assert st["num_answers"] == len(stored) and st["posterior_digest"]
            q = c.get("/api/query").json()
            assert q["step"] == len(stored)
            r = c.post("/api/answer", json={"query_id": q["query_id"], "answer": "right", "answer_id": str(uuid.uuid4())})
            assert r.status_code == 200 and r.json()["step"] == len(stored) + 1
    finally:
        stop.set()
        server.kill()
        server.wait(30)
