"""What both load generators share: the loopback target, a raw socket, and what a run measured.

On a 2-core machine the client shares the CPU with the server, so it must cost far less than
the server per request: an async httpx client saturates its own core long before the server
does (docs/decisions/004-load-generator.md). So each request is a prepared byte string on
a non-blocking socket, one selector loop per run.

Only loopback addresses are accepted: load is never sent anywhere else.
"""

from __future__ import annotations

import ipaddress
import socket
import time
from collections.abc import Sequence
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

    def finish(self, t0: float, cpu0: float, sockets: Sequence[Socket], selector: Any) -> None:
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


class Socket:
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
