"""Connection hygiene on a real ``hynn serve``: WebSocket messages bounded by the largest valid
frame, and HTTP connections that never finish a request closed (raw sockets, uvicorn's own
parsing); a normal request or frame is served throughout."""

from __future__ import annotations

import socket
import struct
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from websockets.sync.client import connect

from csi.geometry import N_ANTENNAS
from service.api.payloads import BYTES_PER_ANTENNA
from tests.conftest import eventually
from tests.service.conftest import Server, ServerFactory
from tests.service.frames import features_bytes, frames_at
from wire import STREAM_HEADER, pack_stream_header

KNN16 = "ula-16-knn"
KEY = "fleet:stream-key"
HEADERS = {"X-API-Key": "stream-key"}


@pytest.fixture(scope="module")
def one_bundle(models_dir: Path) -> Path:
    return models_dir / KNN16


def rss_mb(pid: int) -> float:
    """The resident memory of a process (``VmRSS``), MB."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise AssertionError(f"no VmRSS for {pid}")


def valid_message(t: float) -> bytes:
    h = frames_at(np.array([[-800.0 + 20.0 * t, 1800.0]]), 16)[0]
    return pack_stream_header(t) + features_bytes(h, "cartesian")


def ws_url(server: Server, query: str) -> str:
    return server.url.replace("http://", "ws://") + f"/stream?{query}"


def test_oversized_messages_close_their_sockets_and_memory_stays_bounded(
    server_factory: ServerFactory, one_bundle: Path
) -> None:
    s = server_factory(models=one_bundle, api_keys=[KEY])
    with s.client(headers=HEADERS) as c:
        sid = c.post("/sessions", json={"model": KNN16}).json()["session_id"]
    url = ws_url(s, f"session_id={sid}&layout=cartesian")
    with connect(url, additional_headers=HEADERS, open_timeout=10) as ws:  # warm up the path
        # the client offers permessage-deflate; the server takes none: a compressed message
        # would be known to be too big only once inflated
        assert "Sec-WebSocket-Extensions" not in ws.response.headers
        ws.send(valid_message(0.0))
        assert "filtered" in ws.recv(timeout=10)
    before = rss_mb(s.process.pid)
    closes: list[int | None] = [None] * 4
    query = f"/stream?model={KNN16}&layout=cartesian"

    def run(i: int) -> None:
        closes[i] = flood(s, query, messages=20, size=4 << 20)

    threads = [threading.Thread(target=run, args=(i,)) for i in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    grown = rss_mb(s.process.pid) - before
    assert closes == [1009] * 4, closes  # "message too big", from the frame's header
    assert grown < 100, f"the server grew by {grown:.0f} MB"
    with connect(url, additional_headers=HEADERS, open_timeout=10) as ws:
        ws.send(valid_message(1.0))
        answer = ws.recv(timeout=10)
        largest = valid_message(2.0)[: STREAM_HEADER.size] + bytes(N_ANTENNAS * BYTES_PER_ANTENNA)
        ws.send(largest)  # the largest array's frame passes the limit (no model serves it)
        assert '"seq":1,"status":422' in ws.recv(timeout=10)
    assert '"seq":0' in answer and '"filtered":{' in answer
    with s.client(headers=HEADERS) as c:
        assert c.get(f"/sessions/{sid}").json()["frames"] == 2


def flood(server: Server, path: str, messages: int, size: int) -> int | None:
    """Open a WebSocket on a raw socket and send ``messages`` binary messages of ``size``
    bytes while reading what comes back: the code of the server's close frame, if any.

    A raw socket, not a client library: the server closes while the client is still sending,
    and only the bytes that arrived tell what it said."""
    sock = _open(server)
    sock.sendall(
        f"GET {path} HTTP/1.1\r\nHost: test\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
        f"Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n"
        f"X-API-Key: {HEADERS['X-API-Key']}\r\n\r\n".encode()
    )
    reply = b""
    while b"\r\n\r\n" not in reply:
        reply += sock.recv(4096)
    assert reply.startswith(b"HTTP/1.1 101 "), reply
    received = bytearray(reply.partition(b"\r\n\r\n")[2])
    # FIN + binary, masked, a 64-bit length; the masked payload's bytes do not matter
    frame = bytes([0x82, 0x80 | 127]) + struct.pack("!Q", size) + b"mask" + bytes(size)

    def send() -> None:
        try:
            for _ in range(messages):
                sock.sendall(frame)
        except OSError:  # the server closed: the rest is refused
            pass

    sender = threading.Thread(target=send)
    sender.start()
    sock.settimeout(20)
    try:
        while chunk := sock.recv(65536):
            received += chunk
    except (ConnectionResetError, TimeoutError):
        pass
    sender.join(20)
    sock.close()
    if len(received) >= 4 and received[0] == 0x88:  # a close frame: its code comes first
        return int(struct.unpack("!H", received[2:4])[0])
    return None


def _closed_after(sock: socket.socket, limit_s: float) -> bytes:
    """Read until the server closes: what it sent; fails when still open after ``limit_s``."""
    sock.settimeout(limit_s)
    received = b""
    try:
        while chunk := sock.recv(4096):
            received += chunk
    except TimeoutError:
        pytest.fail(f"still open after {limit_s} s; got {received[:200]!r}")
    except ConnectionResetError:
        pass
    return received


def _open(server: Server) -> socket.socket:
    host, port = server.url.removeprefix("http://").split(":")
    return socket.create_connection((host, int(port)), timeout=10)


HEAD = b"GET /healthz HTTP/1.1\r\nHost: test\r\n\r\n"


def _response(sock: socket.socket) -> bytes:
    """One whole response (its head and its Content-Length of body) read from ``sock``."""
    data = b""
    while b"\r\n\r\n" not in data:
        chunk = sock.recv(4096)
        assert chunk, f"closed mid-response: {data!r}"
        data += chunk
    head, _, body = data.partition(b"\r\n\r\n")
    length = next(
        int(line.split(b":")[1])
        for line in head.split(b"\r\n")
        if line.lower().startswith(b"content-length:")
    )
    while len(body) < length:
        chunk = sock.recv(4096)
        assert chunk, f"closed mid-body: {data!r}"
        body += chunk
    return head + b"\r\n\r\n" + body


def test_requests_that_never_arrive_are_closed(
    server_factory: ServerFactory, one_bundle: Path
) -> None:
    s = server_factory(models=one_bundle, env={"HYNN_HEADER_TIMEOUT_S": "1"})
    idle, half, slow, normal = (_open(s) for _ in range(4))
    half.sendall(b"GET /healthz HTTP/1.1\r\nHost: te")
    slow.sendall(
        b"POST /locate HTTP/1.1\r\nHost: test\r\nContent-Type: application/json\r\n"
        b"Content-Length: 4000\r\n\r\n{"
    )
    # a request in two parts, each well within the timeout, and a keep-alive second request
    normal.sendall(HEAD[:20])
    time.sleep(0.3)
    normal.sendall(HEAD[20:])
    assert _response(normal).startswith(b"HTTP/1.1 200 ")
    stop = threading.Event()

    def trickle() -> None:  # a byte every 0.2 s: never idle, never done
        while not stop.wait(0.2):
            try:
                slow.sendall(b" ")
            except OSError:
                return

    dribbler = threading.Thread(target=trickle)
    dribbler.start()
    try:
        assert _closed_after(idle, 5.0) == b""  # nothing asked, nothing answered
        for sock, what in ((half, b"head"), (slow, b"body")):
            sent = _closed_after(sock, 5.0)
            assert sent.startswith(b"HTTP/1.1 408 "), sent
            assert b"the request's " + what + b" did not arrive within 1 s" in sent
    finally:
        stop.set()
        dribbler.join(5)
    normal.sendall(HEAD)
    assert _response(normal).startswith(b"HTTP/1.1 200 ")
    for sock in (idle, half, slow, normal):
        sock.close()
    metrics = s.client().get("/metrics").text
    assert 'route="/locate",status="408"' in metrics  # counted, not a 500
    assert "Traceback" not in s.log.read_text()


def test_keep_alive_and_the_connection_limit_apply(
    server_factory: ServerFactory, one_bundle: Path
) -> None:
    s = server_factory(
        models=one_bundle, env={"HYNN_KEEP_ALIVE_S": "1", "HYNN_LIMIT_CONCURRENCY": "3"}
    )
    kept = _open(s)
    kept.sendall(HEAD)
    assert _response(kept).startswith(b"HTTP/1.1 200 ")
    _closed_after(kept, 4.0)  # uvicorn's default keep-alive is 5 s
    held = [_open(s), _open(s)]  # with the next one, three open connections
    for sock in held:  # answered: the server holds both (for the 1 s keep-alive)
        sock.sendall(HEAD)
        assert _response(sock).startswith(b"HTTP/1.1 200 ")
    extra = _open(s)
    extra.sendall(HEAD)
    assert _response(extra).startswith(b"HTTP/1.1 503 ")
    for sock in (*held, extra):
        sock.close()

    def answered() -> bool:
        with _open(s) as again:
            again.sendall(HEAD)
            return _response(again).startswith(b"HTTP/1.1 200 ")

    eventually(  # the server notices the closes
        answered, timeout_s=5.0, what="an answer after the other connections closed", interval_s=0.1
    )
