"""HTTP fuzz over a real socket, bounded in count and time, seeded so a failure
reproduces: random JSON shapes, bodies up to 10 MB with and without Content-Length,
non-ASCII in every field and header, right and wrong credentials — sent while a client
answers normally and pool transitions take 1.5 s (so speculation is running most of
the time). Nothing gets a 500, no error echoes what it was sent or grows past 2 KB, every
refusal leaves the answer rows as they were, and ``GET /api/state`` never waits 2 s."""

from __future__ import annotations

import json
import random
import threading
import time
import uuid
from urllib.parse import quote

import httpx
import pytest

from prefekf.app import AnnotationSession, Media, create_app

from apphelpers import SlowEngine, ThreadServer
from rawhttp import request

pytestmark = pytest.mark.slow

SEED = 20260521
MIN_CASES, MAX_CASES = 300, 700  # random requests: at least, at most
NORMAL_ANSWERS = 14         # ... and until the normal client has given this many (8 of them with speculation)
BIG = (70_000, 600_000, 3_000_000, 10_000_000)  # body sizes of the large cases (each twice)
TIME_LIMIT_S = 60.0         # no new case after this
PACE_S = 0.03               # between cases
TOKEN = "fuzz-token-0123456789"
MARK = "ZQXJ~"              # in every generated value: an error that contains it echoed input
FIELDS = ("query_id", "answer", "answer_id", "annotator")
TEXTS = ("é", "ü", "ключ", "字", "😀", "\u202e", "\x00", "\x1f", "\t", "\ud800", "\\", '"', "%", "&", "../", "//", " ")


class Slow(SlowEngine):
    def advance(self, pos, phase, *args, **kwargs):
        if phase == "pool":
            time.sleep(self.delay)
        return self._engine.advance(pos, phase, *args, **kwargs)


def _text(rng: random.Random) -> str:
    return MARK + "".join(rng.choice(TEXTS) if rng.random() < 0.5 else chr(rng.randrange(33, 127)) for _ in range(rng.randrange(1, 12)))


def _json(rng: random.Random, depth: int = 0):
    kind = rng.randrange(8 if depth < 3 else 5)
    if kind == 0:
        return _text(rng)
    if kind == 1:
        return rng.choice([0, -1, 2**63, 1e308, -0.0, 3.5])
    if kind == 2:
        return rng.choice([True, False, None])
    if kind == 3:
        return rng.choice(["left", "right", "equal", "skip", "a", "", "LEFT"])
    if kind == 4:
        return str(uuid.uuid4())
    if kind == 5:
        return [_json(rng, depth + 1) for _ in range(rng.randrange(4))]
    keys = [rng.choice(FIELDS) if rng.random() < 0.7 else _text(rng) for _ in range(rng.randrange(5))]
    return {k: _json(rng, depth + 1) for k in keys}


def _answer_like(rng: random.Random, current: str | None) -> dict:
    body = {"query_id": current if (current and rng.random() < 0.3) else _text(rng),
            "answer": rng.choice(["left", "right", "equal", "skip", _text(rng)]),
            "answer_id": str(uuid.uuid4()) if rng.random() < 0.7 else _text(rng),
            "annotator": rng.choice(["fz", "fz", _text(rng), None])}
    for k in FIELDS:
        if rng.random() < 0.15:
            body.pop(k)
        elif rng.random() < 0.1:
            body[k] = _json(rng)
    if rng.random() < 0.1:
        body[_text(rng)] = _json(rng)
    return {k: v for k, v in body.items() if v is not None or rng.random() < 0.5}


def _encode(rng: random.Random, value) -> bytes:
    r = rng.random()
    if r < 0.08:
        return bytes(rng.randrange(256) for _ in range(rng.randrange(64)))  # not JSON, maybe not UTF-8
    text = json.dumps(value, ensure_ascii=rng.random() < 0.5)
    if r < 0.15:
        text = text[: rng.randrange(len(text) + 1)]  # truncated
    return text.encode("utf-8", "surrogatepass")


def _headers(rng: random.Random) -> list[tuple[bytes, bytes]]:
    h = []
    r = rng.random()
    if r < 0.6:
        h.append((b"Authorization", f"Bearer {TOKEN}".encode()))
    elif r < 0.7:
        h.append((b"Cookie", f"prefekf_token={TOKEN}".encode()))
    elif r < 0.85:
        h.append(rng.choice([(b"Authorization", b"Bearer " + _header_value(_text(rng))),
                             (b"Authorization", b"Bearer \xe9\xff"), (b"Cookie", b"prefekf_token=\xc3\xa9; a=\xff"),
                             (b"Cookie", _header_value(_text(rng)))]))
    if rng.random() < 0.8:
        h.append((b"Content-Type", rng.choice([b"application/json", b"text/plain", b"application/json; charset=\xe9", b"\xff\xfe"])))
    for _ in range(rng.randrange(3)):
        h.append((rng.choice([b"X-Fuzz", b"Accept", b"User-Agent", b"Accept-Language", b"Referer"]), _header_value(_text(rng))))
    return h


def _header_value(text: str) -> bytes:
    """Non-ASCII as raw bytes (obs-text); the control bytes HTTP forbids in a header value left out."""
    return bytes(b for b in text.encode("utf-8", "surrogatepass") if b >= 0x20 and b != 0x7F or b == 0x09)


def _q(text: str) -> str:
    return quote(text.encode("utf-8", "surrogatepass"))


def _target(rng: random.Random, path: str) -> bytes:
    params = []
    for _ in range(rng.randrange(3)):
        params.append((rng.choice(["annotator", "format", "token", _text(rng)]), rng.choice(["fz", "jsonl", _text(rng)])))
    if rng.random() < 0.05:
        params.append(("token", TOKEN))
    q = "&".join(f"{_q(k)}={_q(v)}" for k, v in params)
    return (path + ("?" + q if q else "")).encode()


def _case(rng: random.Random, current: str | None):
    """(method, target, headers, body, chunked) of one random request."""
    r = rng.random()
    headers = _headers(rng)
    if r < 0.55:
        value = _answer_like(rng, current) if rng.random() < 0.7 else _json(rng)
        return b"POST", _target(rng, "/api/answer"), headers, _encode(rng, value), rng.random() < 0.3
    if r < 0.65:
        return b"POST", _target(rng, "/api/undo"), headers, _encode(rng, {"annotator": rng.choice(["fz", _text(rng)])}), False
    if r < 0.75:
        return b"GET", _target(rng, "/api/state"), headers, None, False
    if r < 0.8:
        return b"GET", _target(rng, "/api/export"), headers, None, False
    if r < 0.88:
        path = rng.choice(["/media/" + _q(_text(rng)), "//evil.example/", "/\\evil", "/%2F%2Fevil", "/static/%2e%2e/%2e%2e/x",
                           "/" + _q(_text(rng)), "/api/" + _q(_text(rng))])
        return b"GET", _target(rng, path), headers, None, False
    if r < 0.93:
        return rng.choice([b"PUT", b"DELETE", b"PATCH", b"OPTIONS", b"HEAD"]), _target(rng, "/api/answer"), headers, _encode(rng, _json(rng)), False
    if r < 0.96:
        return b"GET", _target(rng, "/api/query") if rng.random() < 0.5 else b"/api/query?annotator=fz", headers, None, False
    raw = rng.choice(["/api/state?annotator=é", "/é/ü", "/api/answer?x=\x00"]).encode("utf-8")
    return rng.choice([b"GET", b"POST"]), raw, headers, b"{}", False  # raw bytes in the request line


def _big(rng: random.Random, size: int):
    headers = [(b"Authorization", f"Bearer {TOKEN}".encode()), (b"Content-Type", b"application/json")]
    body = b'{"query_id": "' + MARK.encode() + b"x" * size + b'", "answer": "left", "answer_id": "abcdefgh-1234"}'
    return b"POST", b"/api/answer", headers, body, rng.random() < 0.5


class Answerer(threading.Thread):
    """The normal client: answers as 'norm' until stopped; every acknowledged id kept."""

    def __init__(self, base: str):
        super().__init__(daemon=True)
        self.base, self.stop, self.acked, self.inflight, self.errors = base, threading.Event(), set(), None, []

    def run(self) -> None:
        with httpx.Client(base_url=self.base, headers={"Authorization": f"Bearer {TOKEN}"}, timeout=60) as c:
            i = 0
            while not self.stop.is_set():
                q = c.get("/api/query", params={"annotator": "norm"})
                if q.status_code != 200 or q.json().get("done"):
                    self.errors += [] if q.status_code == 200 else [f"query {q.status_code} {q.text[:200]}"]
                    return
                self.inflight = str(uuid.uuid4())
                body = {"query_id": q.json()["query_id"], "answer": ("left", "right", "equal", "skip")[i % 4],
                        "answer_id": self.inflight, "annotator": "norm"}
                r = c.post("/api/answer", json=body)
                if r.status_code != 200:
                    self.errors.append(f"answer {r.status_code} {r.text[:200]}")
                    return
                self.acked.add(self.inflight)
                i += 1
                time.sleep(0.3)


class StatePoller(threading.Thread):
    def __init__(self, base: str):
        super().__init__(daemon=True)
        self.base, self.stop, self.waits, self.updating, self.errors = base, threading.Event(), [], 0, []

    def run(self) -> None:
        with httpx.Client(base_url=self.base, headers={"Authorization": f"Bearer {TOKEN}"}, timeout=60) as c:
            while not self.stop.is_set():
                t0 = time.monotonic()
                r = c.get("/api/state", params={"annotator": "norm"})
                self.waits.append(time.monotonic() - t0)
                if r.status_code != 200:
                    self.errors.append(r.status_code)
                self.updating += int(r.json().get("updating", False))
                time.sleep(0.1)


def _other_rows(session, normal: Answerer) -> set[tuple[str, bool]]:
    """(answer_id, undone) of the rows the normal client did not send."""
    mine = normal.acked | {normal.inflight}
    return {(r["answer_id"], r["undone_at"] is not None) for r in session.store.rows(include_undone=True) if r["answer_id"] not in mine}


def test_http_fuzz_finds_no_500_no_echo_no_lost_rows_and_no_stalled_state(tmp_path, tiny_config, tiny_engine):
    rng = random.Random(SEED)
    s = AnnotationSession(tiny_config, tmp_path / "fuzz.db", engine=Slow(tiny_engine, 1.5), annotator="ann")
    t_start = time.monotonic()
    with s, ThreadServer(create_app(s, Media(s.dataset, s.fingerprint, render=False), token=TOKEN)) as srv:
        normal, poller = Answerer(srv.base), StatePoller(srv.base)
        normal.start()
        while len(normal.acked) < 5 and normal.is_alive():  # past the warm-up: speculation from here on
            time.sleep(0.05)
        poller.start()
        sizes = [size for size in BIG for _ in range(2)]
        big = {k: _big(rng, size) for k, size in zip(rng.sample(range(MIN_CASES), len(sizes)), sizes)}
        statuses: dict[int, int] = {}
        fuzz_acked: set[str] = set()
        current = httpx.get(f"{srv.base}/api/query?annotator=fz", headers={"Authorization": f"Bearer {TOKEN}"}).json()["query_id"]
        try:
            for k in range(MAX_CASES):
                enough = k >= MIN_CASES and len(normal.acked) >= NORMAL_ANSWERS
                if enough or time.monotonic() - t_start > TIME_LIMIT_S or not normal.is_alive():
                    break
                time.sleep(PACE_S)
                case = big.get(k)
                # valid answers for 'fz' only in its warm-up (its pool transitions would take the worker from 'norm')
                method, target, headers, body, chunked = case or _case(rng, current if len(fuzz_acked) < 3 else None)
                before = _other_rows(s, normal)
                reply = request(srv.port, method, target, headers, body, chunked=chunked, timeout=90)
                statuses[reply.status] = statuses.get(reply.status, 0) + 1
                where = f"case {k} (seed {SEED}): {method!r} {target[:120]!r} → {reply.status} {reply.body[:300]!r}"
                assert reply.status == 503 or not 500 <= reply.status < 600, where
                assert reply.status != 0 or not target.isascii(), where  # only a malformed request line may go unanswered
                if reply.status >= 400:
                    assert len(reply.body) <= 2048 and MARK.encode() not in reply.body, where
                    assert _other_rows(s, normal) == before, where  # a refusal changes no row
                elif method == b"POST" and target.startswith(b"/api/answer") and reply.status == 200:
                    fuzz_acked.add(json.loads(body)["answer_id"])
                elif target == b"/api/query?annotator=fz" and reply.status == 200:
                    current = json.loads(reply.body).get("query_id")
        finally:
            normal.stop.set()
            poller.stop.set()
            normal.join(60)
            poller.join(60)
        elapsed = time.monotonic() - t_start
        assert not normal.errors and not poller.errors, (normal.errors, poller.errors)
        stored = {r["answer_id"] for r in s.store.rows(include_undone=True)}
        assert stored == normal.acked | fuzz_acked | ({normal.inflight} & stored)
        assert len(s.store.rows(include_undone=True)) == len(stored)
        worst = max(poller.waits)
        print(f"fuzz: {k + 1} cases in {elapsed:.1f} s, statuses {dict(sorted(statuses.items()))}, normal answers "
              f"{len(normal.acked)}, state polls {len(poller.waits)} (max wait {worst:.3f} s, {poller.updating} while updating), "
              f"speculation {s.speculation}")
        assert worst < 2.0, worst
        assert poller.updating > 0 and len(normal.acked) >= 6  # transitions were running while it polled
