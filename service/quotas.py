"""What one API key may use: token buckets (frames, session creations), and slots for
long-lived connections.

Every limit raises :class:`Refused`, which every transport answers the same way (HTTP: its
status with ``Retry-After``; ``/stream``: a per-message error) and ``/metrics`` counts by its
``reason``. The counters live in the worker process: with ``--workers N`` and replicas each
process grants its own budget (a shared budget would cost a store round trip per frame).
"""

from __future__ import annotations

import asyncio
import math
import time
from collections import deque
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field

#: The owner of requests made without an API key (a server with no keys configured).
ANONYMOUS = "-"


class Refused(Exception):
    """A limit refused the request: ``status`` (429: this key's limit; 503: the server's),
    a ``reason`` for the metrics and a ``retry_after_s`` for the client."""

    def __init__(self, status: int, reason: str, detail: str, retry_after_s: float = 1.0) -> None:
        super().__init__(detail)
        self.status = status
        self.reason = reason
        self.retry_after_s = retry_after_s

    @property
    def retry_after(self) -> str:
        """The ``Retry-After`` header's value: whole seconds, at least 1."""
        return str(max(1, math.ceil(self.retry_after_s)))


@dataclass
class TokenBucket:
    """``rate`` tokens a second, at most ``burst`` saved up."""

    rate: float
    burst: float
    tokens: float
    stamp: float

    def take(self, n: float, now: float) -> float:
        """Take ``n`` tokens: 0.0 when granted, else the seconds until they would be."""
        self.tokens = min(self.burst, self.tokens + (now - self.stamp) * self.rate)
        self.stamp = now
        if n <= self.tokens:
            self.tokens -= n
            return 0.0
        return (n - self.tokens) / self.rate


@dataclass
class RateBudget:
    """A token bucket per API key of some ``unit`` (frames, session creations); buckets left
    full are dropped (memory stays bounded by the keys active within ``burst / rate``
    seconds). Requests without a key are not charged: a server without keys is one tenant,
    bounded by load shedding alone."""

    rate: float
    burst: int
    unit: str = "frames"
    reason: str = "frame_rate"  # the refusals' label in /metrics
    clock: Callable[[], float] = time.monotonic
    _buckets: dict[str, TokenBucket] = field(default_factory=dict)

    def charge(self, owner: str | None, n: int = 1) -> None:
        """Spend ``n`` of ``owner``'s budget, or raise :class:`Refused` (429)."""
        if owner is None:
            return
        now = self.clock()
        bucket = self._buckets.get(owner)
        if bucket is None:
            if len(self._buckets) > 4096:
                self._forget_full(now)
            bucket = self._buckets[owner] = TokenBucket(self.rate, self.burst, self.burst, now)
        if n > self.burst:
            detail = f"{n} {self.unit} at once exceed this key's burst of {self.burst}"
            raise Refused(429, self.reason, f"{detail}; send fewer", self.burst / self.rate)
        wait = bucket.take(n, now)
        if wait > 0.0:
            detail = f"this API key is over its {self.rate:g} {self.unit}/s"
            raise Refused(429, self.reason, detail, wait)

    def wait(self, owner: str | None) -> float:
        """Seconds until ``owner`` could spend one more (0.0: now), spending nothing: lets a
        key that is already over its rate be refused before its request is read."""
        bucket = self._buckets.get(owner) if owner is not None else None
        if bucket is None:
            return 0.0
        tokens = bucket.tokens + (self.clock() - bucket.stamp) * bucket.rate
        return 0.0 if tokens >= 1.0 else (1.0 - tokens) / bucket.rate

    def _forget_full(self, now: float) -> None:
        full = [
            k for k, b in self._buckets.items() if b.tokens + (now - b.stamp) * b.rate >= b.burst
        ]
        for k in full:
            del self._buckets[k]


@dataclass
class Slots:
    """Counted slots for long-lived connections (feeds, WebSockets): at most ``per_key`` per
    API key and ``total`` in all (requests without a key: ``total`` only)."""

    kind: str  # what the slots are for, in messages and reasons ('feeds', 'streams')
    per_key: int
    total: int
    _held: dict[str, int] = field(default_factory=dict)
    _count: int = 0

    @property
    def count(self) -> int:
        return self._count

    def held_by(self, owner: str | None) -> int:
        return self._held.get(owner or ANONYMOUS, 0)

    def acquire(self, owner: str | None) -> None:
        """Take a slot for ``owner`` or raise :class:`Refused` (429 per key, 503 in all)."""
        key = owner or ANONYMOUS
        if owner is not None and self._held.get(key, 0) >= self.per_key:
            raise Refused(
                429,
                f"{self.kind}_per_key",
                f"this API key already has {self.per_key} open {self.kind}; close one first",
                5.0,
            )
        if self._count >= self.total:
            raise Refused(
                503, self.kind, f"the server has {self.total} open {self.kind}; retry later", 5.0
            )
        self._held[key] = self._held.get(key, 0) + 1
        self._count += 1

    def release(self, owner: str | None) -> None:
        key = owner or ANONYMOUS
        left = self._held.get(key, 0) - 1
        if left > 0:
            self._held[key] = left
        else:
            self._held.pop(key, None)
        self._count = max(0, self._count - 1)

    @contextmanager
    def hold(self, owner: str | None) -> Iterator[None]:
        self.acquire(owner)
        try:
            yield
        finally:
            self.release(owner)


#: Another key that asked for a turn this recently makes the worker shared (s).
SHARED_WINDOW_S = 1.0


@dataclass
class _KeyTurns:
    served: int = 0  # requests of the key being served
    waiters: deque[asyncio.Future[None]] = field(default_factory=deque)  # oldest first


@dataclass
class Turns:
    """How many requests of one API key are served at once: ``per_key`` while the key has the
    worker to itself, ``shared_per_key`` while another key asked for a turn within
    :data:`SHARED_WINDOW_S`; the later ones wait their turn in order (at most ``waiting``,
    then 429).

    The event loop interleaves the requests it holds, so another key's frame waits behind a
    step of each request of a flooding key: one at a time keeps a flood from slowing the other
    keys (docs/decisions/001-per-key-limits.md), and a key alone keeps the several in flight
    that let its frames share a micro-batch. Frames of different keys still share batches."""

    per_key: int
    waiting: int
    shared_per_key: int = 1
    clock: Callable[[], float] = time.monotonic
    _keys: dict[str, _KeyTurns] = field(default_factory=dict)
    _asked: dict[str, float] = field(default_factory=dict)  # owner -> its latest request's clock

    async def acquire(self, owner: str) -> None:
        """Wait for one of ``owner``'s turns, or raise :class:`Refused` (429) when too many
        of its requests wait already."""
        self._asked[owner] = self.clock()
        turns = self._keys.setdefault(owner, _KeyTurns())
        if not turns.waiters and turns.served < self._limit(owner):
            turns.served += 1
            return
        if len(turns.waiters) >= self.waiting:
            raise Refused(
                429,
                "in_flight",
                f"this API key has {turns.served} requests being served and "
                f"{len(turns.waiters)} waiting; wait for their answers",
                1.0,
            )
        turn: asyncio.Future[None] = asyncio.get_running_loop().create_future()
        turns.waiters.append(turn)
        try:
            await turn
        except BaseException:
            if turn.done() and not turn.cancelled():
                self.release(owner)  # the turn came as the wait was cancelled: pass it on
            else:
                if turn in turns.waiters:  # (a release may have dropped it already)
                    turns.waiters.remove(turn)
                self._forget_if_idle(owner)
            raise

    def release(self, owner: str) -> None:
        turns = self._keys[owner]
        turns.served -= 1
        limit = self._limit(owner)
        while turns.waiters and turns.served < limit:
            turn = turns.waiters.popleft()
            if not turn.done():
                turn.set_result(None)
                turns.served += 1
        self._forget_if_idle(owner)

    def _limit(self, owner: str) -> int:
        """``shared_per_key`` if another key asked for a turn lately, else ``per_key``."""
        now = self.clock()
        for other in [o for o, t in self._asked.items() if now - t > SHARED_WINDOW_S]:
            del self._asked[other]
        shared = len(self._asked) > (owner in self._asked)
        return min(self.shared_per_key, self.per_key) if shared else self.per_key

    def _forget_if_idle(self, owner: str) -> None:
        turns = self._keys.get(owner)
        if turns is not None and turns.served == 0 and not turns.waiters:
            del self._keys[owner]


@dataclass
class HeldRefusals:
    """A key already over its rate gets its 429 after ``hold_s``, not at once, for at most
    ``per_key`` of its requests at a time (later ones are answered at once). A client that
    ignores ``Retry-After`` and resends as fast as its answers come then makes a few refusals
    a second per connection instead of thousands: the server's and the host's CPU go to the
    keys within their budget. Clients that honour ``Retry-After`` never notice the hold."""

    hold_s: float
    per_key: int
    _held: dict[str, int] = field(default_factory=dict)

    async def hold(self, owner: str) -> None:
        """Wait ``hold_s`` unless ``owner`` has ``per_key`` refusals held already."""
        held = self._held.get(owner, 0)
        if self.hold_s <= 0.0 or held >= self.per_key:
            return
        self._held[owner] = held + 1
        try:
            await asyncio.sleep(self.hold_s)
        finally:
            left = self._held[owner] - 1
            if left:
                self._held[owner] = left
            else:
                del self._held[owner]
