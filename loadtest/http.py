"""The HTTP/1.1 load generator: pre-built keep-alive requests on raw sockets, one loop.

A response is read by its Content-Length only. Two modes:

- closed loop: ``concurrency`` connections, each sends the next request when its answer arrives;
- open loop: requests are due at a fixed rate whatever the server does, and latency is counted
  from the moment each was due (no coordinated omission); a request waits for a free connection.
"""

from __future__ import annotations

import selectors
import time
from collections import deque
from collections.abc import Callable, Sequence

from loadtest.sockets import LoadError, LoadResult, Socket, Target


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


class _Connection(Socket):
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
            # wait for requests that must queue anyway takes the server's CPU
            # (docs/decisions/004-load-generator.md).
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
