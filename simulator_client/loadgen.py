"""A lean HTTP/1.1 and WebSocket load generator: pre-built requests on raw sockets, one loop.

On a 2-core machine the client shares the CPU with the server, so it must cost far less than
the server per request: one async httpx process saturates its own core near 800 requests/s, while
a raw keep-alive client drives uvicorn past 3,000/s. Each request here is a prepared byte string;
a response is read by its Content-Length only. Two modes:

- closed loop: ``concurrency`` connections, each sends the next request when its answer arrives;
- open loop: requests are due at a fixed rate whatever the server does, and latency is counted
  from the moment each was due (no coordinated omission); a request waits for a free connection.

:func:`run_ws_load` drives WebSockets (``/stream``) in closed loop, each connection keeping
``depth`` messages in flight (pipelining). Its frames are masked with the zero key (legal
framing that leaves the payload as it is), so a message costs a header and one copy.

Only loopback addresses are accepted: load is never sent anywhere else.
"""

from __future__ import annotations

import base64
import ipaddress
import os
import selectors
import socket
import struct
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any
from urllib.parse import urlsplit

import numpy as np


class LoadError(Exception):
    """The target refused the load test (not loopback, unreachable, or broke the protocol)."""


@dataclass(frozen=True)
class Target:
    host: str
    port: int

    @classmethod
    def from_url(cls, url: str) -> Target:
        parts = urlsplit(url)
        if parts.scheme != "http" or not parts.hostname:
            raise LoadError(f"load tests need an http:// URL, got {url!r}")
        host = parts.hostname
        address = "127.0.0.1" if host == "localhost" else host
        try:
            loopback = ipaddress.ip_address(address).is_loopback
        except ValueError:
            loopback = False
        if not loopback:
            raise LoadError(f"load tests target loopback addresses only, not {host!r}")
        return cls(address, parts.port or 80)


def build_request(
    target: Target,
    method: str,
    path: str,
    body: bytes,
    content_type: str,
    headers: dict[str, str] | None = None,
) -> bytes:
    """The exact bytes of one keep-alive HTTP/1.1 request."""
    lines = [
        f"{method} {path} HTTP/1.1",
        f"Host: {target.host}:{target.port}",
        f"Content-Type: {content_type}",
        f"Content-Length: {len(body)}",
        *(f"{k}: {v}" for k, v in (headers or {}).items()),
        "",
        "",
    ]
    return "\r\n".join(lines).encode() + body


@dataclass
class LoadResult:
    """Latencies (s) of completed requests, with counts and the client's own CPU time."""

    mode: str
    latencies_s: list[float] = field(default_factory=list)
    errors: int = 0
    status_counts: dict[int, int] = field(default_factory=dict)
    wall_s: float = 0.0
    client_cpu_s: float = 0.0
    offered_rate: float | None = None
    concurrency: int = 0
    #: Open loop: requests that fell due but found no free connection before the end.
    unsent: int = 0
    #: Messages each connection keeps in flight (WebSocket pipelining; HTTP: 1).
    depth: int = 1

    @property
    def completed(self) -> int:
        return len(self.latencies_s)

    @property
    def throughput(self) -> float:
        return self.completed / self.wall_s if self.wall_s else 0.0

    @property
    def client_cpu_share(self) -> float:
        """Fraction of one core the generator itself used."""
        return self.client_cpu_s / self.wall_s if self.wall_s else 0.0

    def count(self, status: int, latency_s: float) -> None:
        """One answer: its latency when it succeeded, else an error."""
        self.status_counts[status] = self.status_counts.get(status, 0) + 1
        if 200 <= status < 300:
            self.latencies_s.append(latency_s)
        else:
            self.errors += 1

    def finish(self, t0: float, cpu0: float, sockets: Sequence[_Socket], selector: Any) -> None:
        """Stop the clocks and close the sockets."""
        self.wall_s = time.perf_counter() - t0
        self.client_cpu_s = time.process_time() - cpu0
        for c in sockets:
            c.close()
        selector.close()

    def percentile_ms(self, q: float) -> float:
        if not self.latencies_s:
            return float("nan")
        return float(np.percentile(np.asarray(self.latencies_s), q) * 1000.0)

    def summary(self) -> dict[str, float | int | str | None]:
        return {
            "mode": self.mode,
            "concurrency": self.concurrency,
            "depth": self.depth,
            "offered_rate": self.offered_rate,
            "completed": self.completed,
            "errors": self.errors,
            "unsent": self.unsent,
            "frames_per_s": round(self.throughput, 1),
            "p50_ms": round(self.percentile_ms(50), 2),
            "p95_ms": round(self.percentile_ms(95), 2),
            "p99_ms": round(self.percentile_ms(99), 2),
            "max_ms": round(self.percentile_ms(100), 2),
            "client_cpu_share": round(self.client_cpu_share, 3),
        }


class _Socket:
    """A TCP connection to the target: what is queued in ``outgoing`` goes out as the socket
    takes it, what arrives collects in ``buffer``."""

    def __init__(self, target: Target) -> None:
        self.sock = socket.create_connection((target.host, target.port), timeout=5)
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.buffer = bytearray()
        self.outgoing: bytes | memoryview = b""

    def flush(self) -> None:
        while self.outgoing:
            try:
                sent = self.sock.send(self.outgoing)
            except BlockingIOError:
                return
            self.outgoing = self.outgoing[sent:]

    def receive(self, closed: str) -> None:
        """Append what has arrived to ``buffer``; ``closed``: the error if the server hung up."""
        while True:
            try:
                chunk = self.sock.recv(1 << 16)
            except BlockingIOError:
                break
            if not chunk:
                raise LoadError(closed)
            self.buffer += chunk
            if len(chunk) < (1 << 16):
                break

    def close(self) -> None:
        self.sock.close()


class _Connection(_Socket):
    """One keep-alive socket with at most one request in flight."""

    def __init__(self, target: Target, index: int) -> None:
        super().__init__(target)
        self.sock.setblocking(False)
        self.index = index
        self.requests_sent = 0
        self.started = 0.0  # when the request in flight was due

    def send(self, request: bytes, due: float) -> None:
        self.requests_sent += 1
        self.started = due
        self.outgoing = memoryview(request)
        self.flush()

    def read_response(self) -> int | None:
        """Read what is there; the status once a whole response has arrived, else None."""
        self.receive("the server closed a keep-alive connection")
        head_end = self.buffer.find(b"\r\n\r\n")
        if head_end < 0:
            return None
        head = self.buffer[:head_end].decode("latin-1").split("\r\n")
        length = 0
        for line in head[1:]:
            name, _, value = line.partition(":")
            if name.strip().lower() == "content-length":
                length = int(value)
        total = head_end + 4 + length
        if len(self.buffer) < total:
            return None
        del self.buffer[:total]
        return int(head[0].split()[1])


#: Builds the next request of one connection: (connection index, requests it has sent so far).
#: A connection has one request in flight, so its requests arrive in order (a robot's session).
RequestFactory = Callable[[int, int], bytes]


def run_load(
    target: Target,
    requests: Sequence[bytes] | RequestFactory,
    *,
    duration_s: float,
    concurrency: int = 8,
    rate: float | None = None,
    max_requests: int = 200_000,
) -> LoadResult:
    """Closed loop (``rate`` None) or open loop at ``rate`` requests/s; bounded in time and count.

    ``requests`` are sent round robin (e.g. frames of different positions), or built per
    connection by a :data:`RequestFactory`.
    """
    if duration_s <= 0 or concurrency < 1:
        raise ValueError("duration and concurrency must be positive")
    result = LoadResult(
        mode="closed" if rate is None else "open", offered_rate=rate, concurrency=concurrency
    )
    try:
        connections = [_Connection(target, i) for i in range(concurrency)]
    except OSError as exc:
        raise LoadError(f"cannot connect to {target.host}:{target.port}: {exc}") from None
    selector = selectors.DefaultSelector()
    for c in connections:
        selector.register(c.sock, selectors.EVENT_READ, c)
    idle: deque[_Connection] = deque(connections)
    cpu0, t0 = time.process_time(), time.perf_counter()
    end = t0 + duration_s
    sent = 0
    next_due = t0
    in_flight = 0
    try:
        while True:
            now = time.perf_counter()
            # Launch what is due on free connections.
            while idle and sent < max_requests and now < end and (rate is None or next_due <= now):
                c = idle.popleft()
                due = now if rate is None else next_due
                if callable(requests):
                    c.send(requests(c.index, c.requests_sent), due)
                else:
                    c.send(requests[sent % len(requests)], due)
                sent += 1
                in_flight += 1
                if rate is not None:
                    next_due += 1.0 / rate
            if in_flight == 0 and (now >= end or sent >= max_requests):
                break
            # Wake for the next due time only when a connection is free to send it: a busy
            # wait for requests that must queue anyway took 77 % of a core from the server.
            wait_for_due = rate is not None and idle and sent < max_requests
            timeout = max(0.0, min(0.05, next_due - now)) if wait_for_due else 0.05
            for key, _ in selector.select(timeout):
                c = key.data
                c.flush()
                status = c.read_response()
                if status is None:
                    continue
                done = time.perf_counter()
                in_flight -= 1
                result.count(status, done - c.started)
                idle.append(c)
            if time.perf_counter() > end + 30:  # answers that never come are errors
                result.errors += in_flight
                break
        if rate is not None:
            result.unsent = max(0, min(max_requests, int(duration_s * rate)) - sent)
    finally:
        result.finish(t0, cpu0, connections, selector)
    return result


# --- WebSocket ------------------------------------------------------------------------------


def ws_frame(payload: bytes, opcode: int = 0x2) -> bytes:
    """One final client frame (binary by default), masked with the zero key."""
    n = len(payload)
    if n < 126:
        head = struct.pack("!BB", 0x80 | opcode, 0x80 | n)
    elif n < 1 << 16:
        head = struct.pack("!BBH", 0x80 | opcode, 0x80 | 126, n)
    else:
        head = struct.pack("!BBQ", 0x80 | opcode, 0x80 | 127, n)
    return head + b"\0\0\0\0" + payload


class _WsConnection(_Socket):
    """One WebSocket with up to ``depth`` messages in flight, answered in order."""

    def __init__(self, target: Target, index: int, path: str, headers: dict[str, str]) -> None:
        super().__init__(target)
        self.index = index
        self.messages_sent = 0
        self.sent_at: deque[float] = deque()
        key = base64.b64encode(os.urandom(16)).decode()
        lines = [
            f"GET {path} HTTP/1.1",
            f"Host: {target.host}:{target.port}",
            "Upgrade: websocket",
            "Connection: Upgrade",
            f"Sec-WebSocket-Key: {key}",
            "Sec-WebSocket-Version: 13",
            *(f"{k}: {v}" for k, v in headers.items()),
            "",
            "",
        ]
        self.sock.sendall("\r\n".join(lines).encode())
        head = b""
        while b"\r\n\r\n" not in head:
            chunk = self.sock.recv(4096)
            if not chunk:
                raise LoadError(f"the server closed the WebSocket handshake of {path}")
            head += chunk
        head, _, rest = head.partition(b"\r\n\r\n")
        status = head.split(b"\r\n", 1)[0].decode("latin-1")
        if status.split()[1:2] != ["101"]:
            raise LoadError(f"WebSocket handshake of {path} refused: {status}: {rest[:200]!r}")
        self.buffer += rest
        self.sock.setblocking(False)

    def queue(self, payload: bytes, now: float) -> None:
        """Frame a message for the next :meth:`flush` (one write for all that are queued)."""
        self.messages_sent += 1
        self.sent_at.append(now)
        self.outgoing = bytes(self.outgoing) + ws_frame(payload)

    def read_messages(self) -> list[bytes]:
        """The whole data messages that have arrived (pings answered, close an error)."""
        self.receive("the server closed a WebSocket")
        out = []
        buf = self.buffer
        while len(buf) >= 2:
            n, offset = buf[1] & 0x7F, 2
            if n == 126:
                n, offset = int.from_bytes(buf[2:4], "big"), 4
            elif n == 127:
                n, offset = int.from_bytes(buf[2:10], "big"), 10
            if len(buf) < offset + n:
                break
            opcode, payload = buf[0] & 0x0F, bytes(buf[offset : offset + n])
            if not buf[0] & 0x80 or buf[1] & 0x80:
                raise LoadError("a fragmented or masked server frame (not expected here)")
            del buf[: offset + n]
            if opcode == 0x8:
                raise LoadError(f"the server closed a WebSocket: {payload[2:]!r}")
            if opcode == 0x9:  # ping -> pong
                self.outgoing = bytes(self.outgoing) + ws_frame(payload, 0xA)
                self.flush()
            elif opcode in (0x1, 0x2):
                out.append(payload)
        return out


#: Builds the next message of one WebSocket: (connection index, messages it has sent so far).
MessageFactory = Callable[[int, int], bytes]


def run_ws_load(
    target: Target,
    paths: Sequence[str],
    messages: MessageFactory,
    *,
    duration_s: float,
    depth: int = 1,
    headers: dict[str, str] | None = None,
    max_messages: int = 200_000,
) -> LoadResult:
    """Closed loop over one WebSocket per path, ``depth`` messages in flight on each.

    An answer is an error when it has a ``"status"`` (``/stream``'s error messages); latency
    runs from a message's sending to its answer."""
    if duration_s <= 0 or depth < 1 or not paths:
        raise ValueError("duration, depth and the paths must be positive / non-empty")
    result = LoadResult(mode="closed", concurrency=len(paths), depth=depth)
    try:
        connections = [_WsConnection(target, i, p, headers or {}) for i, p in enumerate(paths)]
    except OSError as exc:
        raise LoadError(f"cannot connect to {target.host}:{target.port}: {exc}") from None
    selector = selectors.DefaultSelector()
    for c in connections:
        selector.register(c.sock, selectors.EVENT_READ, c)
    cpu0, t0 = time.process_time(), time.perf_counter()
    end = t0 + duration_s
    sent = in_flight = 0

    def top_up(c: _WsConnection, now: float) -> None:
        nonlocal sent, in_flight
        while len(c.sent_at) < depth and now < end and sent < max_messages:
            c.queue(messages(c.index, c.messages_sent), now)
            sent += 1
            in_flight += 1
        c.flush()

    try:
        now = time.perf_counter()
        for c in connections:
            top_up(c, now)
        while in_flight:
            for key, _ in selector.select(0.05):
                c = key.data
                c.flush()
                answers = c.read_messages()
                done = time.perf_counter()
                for answer in answers:
                    started = c.sent_at.popleft()
                    in_flight -= 1
                    result.count(_ws_status(answer), done - started)
                top_up(c, done)
            if time.perf_counter() > end + 30:  # answers that never come are errors
                result.errors += in_flight
                break
    finally:
        result.finish(t0, cpu0, connections, selector)
    return result


def _ws_status(answer: bytes) -> int:
    """200 for an answer, the ``status`` of an error message."""
    marker = answer.find(b'"status":')
    if marker < 0:
        return 200
    digits = answer[marker + 9 : marker + 12]
    return int(digits) if digits.isdigit() else 0
