"""Helpers of the app tests (constants, answering, a server subprocess)."""

from __future__ import annotations

import os
import subprocess
import sys
import socket
import time
from pathlib import Path

#: 4 warm-up + 46 labels = 50 answers per annotator (the concurrency test's count).
TINY = dict(dataset="synthetic", segment_length=10, pool_size=300, test_size=100, budget=46, warmup=4, num_samples=8,
            subspace_dim=20, method_options={"sgd": {"num_steps": 60, "burnin": 10}})
SRC = Path(__file__).resolve().parents[2] / "src"


def answer_all(session, answers, annotator=None):
    """Answer the next queries with ``answers`` (a list of left/right/equal/skip/a/b or
    'oracle'); returns the queries answered."""
    asked = []
    for a in answers:
        q = session.next_query(annotator)
        assert q is not None
        session.answer(q.query_id, session.oracle_answer(q) if a == "oracle" else a, annotator=annotator)
        asked.append(q)
    return asked


def server_args(dataset, store, *extra: str) -> list[str]:
    """``prefekf annotate`` flags of the server tests: a small task on ``dataset`` (the
    same learner flags everywhere, so JAX's compilation cache serves every start after
    the first)."""
    return ["--dataset", str(dataset), "--store", str(store), "--segment-length", "20", "--pool-size", "200",
            "--test-size", "50", "--budget", "12", "--warmup", "3", "--num-samples", "8", "--subspace-dim", "20",
            "-o", "sgd.num_steps=60", "-o", "sgd.burnin=10", *extra]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_server(args: list[str], port: int, env_extra: dict | None = None, timeout: float = 240.0) -> subprocess.Popen:
    """``prefekf annotate ARGS --port PORT`` in a subprocess; returns once it answers."""
    import urllib.request

    env = {**os.environ, "PYTHONPATH": str(SRC) + os.pathsep + os.environ.get("PYTHONPATH", ""), **(env_extra or {})}
    proc = subprocess.Popen([sys.executable, "-c", "from prefekf.cli import main; main()", "annotate", *args, "--port", str(port)],
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if proc.poll() is not None:
            raise RuntimeError(f"server exited {proc.returncode}: {proc.stdout.read()}")
        try:
            urllib.request.urlopen(f"http://127.0.0.1:{port}/api/state", timeout=2).read()
            return proc
        except OSError:
            time.sleep(0.3)
    proc.kill()
    raise RuntimeError(f"server did not start in {timeout} s")


class SlowEngine:
    """An engine whose transitions take ``delay`` seconds longer (a bigger model's), to
    test what waits on them; results are the wrapped engine's."""

    def __init__(self, engine, delay: float):
        self._engine, self.delay = engine, delay

    def __getattr__(self, name):
        return getattr(self._engine, name)

    def advance(self, *args, **kwargs):
        time.sleep(self.delay)
        return self._engine.advance(*args, **kwargs)


class ThreadServer:
    """uvicorn serving ``app`` on a free port in a daemon thread (a real socket and event
    loop, in this process): ``with ThreadServer(app) as srv: srv.port``."""

    def __init__(self, app):
        import uvicorn

        self.port = free_port()
        self.server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=self.port, log_level="warning"))
        self.thread = None

    def __enter__(self) -> "ThreadServer":
        import threading

        self.thread = threading.Thread(target=self.server.run, daemon=True)
        self.thread.start()
        t0 = time.monotonic()
        while not self.server.started:
            if time.monotonic() - t0 > 30 or not self.thread.is_alive():
                raise RuntimeError("the server did not start")
            time.sleep(0.02)
        return self

    @property
    def base(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def __exit__(self, *exc) -> None:
        self.server.should_exit = True
        self.thread.join(15)
