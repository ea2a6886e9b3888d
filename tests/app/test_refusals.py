"""A refused ``prefekf annotate`` start is one line, exit 2, and leaves the store's files
exactly as they were — existence and bytes of ``.db``, ``-wal``, ``-shm`` and ``.journal``
(here of a store left by a killed server, WAL not checkpointed). A port in use, a bad
``--host`` or ``--token`` is refused before the dataset is loaded or a store is made."""

from __future__ import annotations

import hashlib
import shutil
import socket
from pathlib import Path

import pytest
from typer.testing import CliRunner

from prefekf.app import AnnotationSession, StoreError
from prefekf.cli import app

from apphelpers import answer_all, free_port

#: the flags of apphelpers.TINY
FLAGS = ["--dataset", "synthetic", "--segment-length", "10", "--pool-size", "300", "--test-size", "100", "--budget", "46",
         "--warmup", "4", "--num-samples", "8", "--subspace-dim", "20", "-o", "sgd.num_steps=60", "-o", "sgd.burnin=10"]
SUFFIXES = ("", "-wal", "-shm", ".journal")


def _files(p: Path) -> dict[str, str | None]:
    return {s: (hashlib.sha256(Path(f"{p}{s}").read_bytes()).hexdigest() if Path(f"{p}{s}").exists() else None) for s in SUFFIXES}


@pytest.fixture
def left_by_a_killed_server(tmp_path, tiny_config, tiny_engine) -> Path:
    """A store with 6 answers as a SIGKILLed server leaves it: its files copied while open."""
    live = tmp_path / "live"
    live.mkdir()
    s = AnnotationSession(tiny_config, live / "a.db", engine=tiny_engine, annotator="ann")
    answer_all(s, ["oracle"] * 6)
    s.state()
    image = tmp_path / "image"
    image.mkdir()
    for suffix in SUFFIXES:
        shutil.copyfile(f"{live / 'a.db'}{suffix}", image / f"a.db{suffix}")
    s.close()
    files = _files(image / "a.db")
    assert files["-wal"] is not None and files["-shm"] is not None
    return image / "a.db"


def _annotate(*args: str):
    return CliRunner().invoke(app, ["annotate", *args])


def _one_error_line(output: str) -> str:
    errors = [line for line in output.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and "Traceback" not in output and "open http" not in output, output
    return errors[0]


@pytest.mark.parametrize("change, named", [
    (["--seed", "1"], "--seed 0 (store) vs 1 (now)"),
    (["--shared-posterior"], "--shared-posterior"),
    (["--num-samples", "9"], "--num-samples 8 (store) vs 9 (now)"),  # a later flag wins
])
def test_a_refused_start_leaves_the_store_files_as_they_were(left_by_a_killed_server, change, named):
    store = left_by_a_killed_server
    before = _files(store)
    r = _annotate(*FLAGS, *change, "--store", str(store), "--port", str(free_port()))
    assert r.exit_code == 2, r.output
    assert named in _one_error_line(r.output)
    assert _files(store) == before


def test_a_refused_session_leaves_the_store_files_as_they_were(left_by_a_killed_server, tiny_config):
    before = _files(left_by_a_killed_server)
    with pytest.raises(StoreError, match="--seed"):
        AnnotationSession(tiny_config.replace(seed=3), left_by_a_killed_server)
    assert _files(left_by_a_killed_server) == before
    with AnnotationSession(tiny_config, left_by_a_killed_server, annotator="ann") as s:  # the right settings continue
        assert s.state()["num_answers"] == 6


def test_a_port_in_use_is_refused_before_anything_else(tmp_path):
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen(1)
        port = busy.getsockname()[1]
        r = _annotate(*FLAGS, "--store", str(tmp_path / "new.db"), "--port", str(port))
    assert r.exit_code == 2, r.output
    line = _one_error_line(r.output)
    assert f"cannot listen on 127.0.0.1:{port}" in line and "choose another --port" in line
    assert "loading" not in r.output and list(tmp_path.iterdir()) == []  # no dataset loaded, no store, no lock file


@pytest.mark.parametrize("host, says", [("256.0.0.1", "--host 256.0.0.1: not an address"),
                                        ("no-such-host.invalid", "--host no-such-host.invalid: not an address"),
                                        ("192.0.2.1", "not an address of this machine")])
def test_a_bad_host_is_refused_before_anything_else(tmp_path, host, says):
    r = _annotate(*FLAGS, "--store", str(tmp_path / "new.db"), "--host", host, "--port", str(free_port()), "--token", "a-long-token")
    assert r.exit_code == 2, r.output
    assert says in _one_error_line(r.output)
    assert "loading" not in r.output and list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("token", ["tökén", "tökén-tökén-tökén", "with spaces in it", "short"])
def test_an_unusable_token_is_refused_at_start(tmp_path, token):
    r = _annotate(*FLAGS, "--store", str(tmp_path / "new.db"), "--token", token, "--port", str(free_port()))
    assert r.exit_code == 2, r.output
    line = _one_error_line(r.output)
    assert line.startswith("error: --token: expected") and token not in line
    assert list(tmp_path.iterdir()) == []
