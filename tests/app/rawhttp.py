"""A small HTTP/1.1 client over a plain socket, for the server tests that need what
ordinary clients will not send: arbitrary bytes in the request line and headers, a
body with or without Content-Length (chunked), sent in pieces while the client watches
for an early response (a 413 before the body is through)."""

from __future__ import annotations

import select
import socket
import time
from dataclasses import dataclass


@dataclass
class Reply:
    status: int                 # 0: the connection closed without a response
    headers: dict[bytes, bytes]
    body: bytes
    elapsed: float              # seconds from connecting to the whole response
    body_sent: int              # bytes of the request body sent before the response came


def _head(method: bytes, target: bytes, headers: list[tuple[bytes, bytes]]) -> bytes:
    lines = [method + b" " + target + b" HTTP/1.1", b"Host: 127.0.0.1", b"Connection: close"]
    lines += [k + b": " + v for k, v in headers]
    return b"\r\n".join(lines) + b"\r\n\r\n"


def _pieces(body: bytes, chunked: bool, piece: int):
    for i in range(0, len(body), piece):
        part = body[i:i + piece]
        yield (b"%x\r\n" % len(part) + part + b"\r\n") if chunked else part, len(part)
    if chunked:
        yield b"0\r\n\r\n", 0


def _parse(data: bytes) -> tuple[int, dict[bytes, bytes], bytes] | None:
    """(status, headers, body) once ``data`` holds a whole response, else None."""
    end = data.find(b"\r\n\r\n")
    if end < 0:
        return None
    lines = data[:end].split(b"\r\n")
    status = int(lines[0].split()[1])
    headers = {k.strip().lower(): v.strip() for k, _, v in (line.partition(b":") for line in lines[1:])}
    rest = data[end + 4:]
    if b"content-length" in headers:
        n = int(headers[b"content-length"])
        return (status, headers, rest[:n]) if len(rest) >= n else None
    if headers.get(b"transfer-encoding", b"").lower() == b"chunked":
        body, pos = b"", 0
        while True:
            eol = rest.find(b"\r\n", pos)
            if eol < 0:
                return None
            size = int(rest[pos:eol].split(b";")[0], 16)
            if size == 0:
                return status, headers, body
            if len(rest) < eol + 2 + size + 2:
                return None
            body += rest[eol + 2:eol + 2 + size]
            pos = eol + 2 + size + 2
    return None  # read until close


def request(port: int, method: bytes, target: bytes, headers: list[tuple[bytes, bytes]] = (), body: bytes | None = None, *,
            chunked: bool = False, piece: int = 64 * 1024, pause: float = 0.0, timeout: float = 30.0) -> Reply:
    """Send one request and read its response (``Connection: close``); the body goes in
    ``piece``-byte pieces, ``pause`` seconds apart, until the whole body or a response."""
    headers = list(headers)
    if body is not None:
        headers.append((b"Transfer-Encoding", b"chunked") if chunked else (b"Content-Length", str(len(body)).encode()))
    t0 = time.monotonic()
    data, sent = b"", 0
    with socket.create_connection(("127.0.0.1", port), timeout=timeout) as s:
        s.sendall(_head(method, target, headers))
        try:
            for raw, n in (_pieces(body, chunked, piece) if body is not None else ()):
                if select.select([s], [], [], 0)[0]:
                    break  # the server answered before the body was through
                s.sendall(raw)
                sent += n
                if pause:
                    time.sleep(pause)
        except (BrokenPipeError, ConnectionResetError):
            pass
        deadline = t0 + timeout
        while time.monotonic() < deadline:
            parsed = _parse(data)
            if parsed is not None:
                return Reply(*parsed, time.monotonic() - t0, sent)
            s.settimeout(max(0.01, deadline - time.monotonic()))
            try:
                more = s.recv(65536)
            except (ConnectionResetError, socket.timeout):
                more = b""
            if not more:
                break
            data += more
    parsed = _parse(data)
    if parsed is None and data.find(b"\r\n\r\n") >= 0:  # a body delimited by the close
        end = data.find(b"\r\n\r\n")
        first = data[:end].split(b"\r\n")
        parsed = (int(first[0].split()[1]), {}, data[end + 4:])
    if parsed is None:
        return Reply(0, {}, data, time.monotonic() - t0, sent)
    return Reply(*parsed, time.monotonic() - t0, sent)
