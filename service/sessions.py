"""Robot sessions and where they live: in this process, or in Redis for several workers.

A session is a small JSON-serialisable record (the filter state is plain lists), so both stores
hold the same thing. Every store bounds its memory: at most ``max_sessions`` records (the least
recently used is evicted) and none idle for longer than ``idle_s``. Frames of one session are
applied with an atomic read-modify-write (a lock-free section of the event loop in memory, a
``WATCH``/``MULTI`` transaction in Redis), so two workers never interleave one robot's frames.
"""

from __future__ import annotations

import asyncio
import logging
import secrets
import time
from collections import OrderedDict
from collections.abc import AsyncIterator, Callable
from contextlib import asynccontextmanager
from typing import Any, Protocol, TypeVar

import orjson
from pydantic import BaseModel, Field

from service.kalman import FilterState, KalmanConfig

log = logging.getLogger("service.sessions")
T = TypeVar("T")

#: What one row of a session's trail holds, in order (None where it does not apply): the frame's
#: number in the session, the service's wall clock when it was filtered (s), the frame's
#: timestamp (s), the raw fix and its std (m), the filtered position (m), the filtered 2 x 2
#: covariance (m^2: xx, xy, yy), :data:`TRAIL_FLAGS` and the model's time for the frame (ms).
TRAIL_FIELDS = (
    "seq", "wall", "t", "raw_x", "raw_y", "raw_sx", "raw_sy",
    "x", "y", "pxx", "pxy", "pyy", "flags", "inference_ms",
)  # fmt: skip
#: Bits of a trail row's ``flags``: the gate accepted / rejected the fix, the filter re-localised,
#: the filter took a re-localisation back (went back to the track it had left).
TRAIL_FLAGS = {"accepted": 1, "rejected": 2, "reinitialised": 4, "reverted": 8}
#: Rows a session keeps: enough for a map polling a few times a second at robot rates, and short
#: because the record is serialised into the store on every frame.
TRAIL_LENGTH = 20


class SessionRecord(BaseModel):
    """One robot's session as stored."""

    session_id: str = Field(default_factory=lambda: secrets.token_urlsafe(24))
    model_id: str
    owner: str | None = None  # a digest of the API key that created it
    kalman_enabled: bool = True
    kalman: KalmanConfig = Field(default_factory=KalmanConfig)
    filter: FilterState = Field(default_factory=FilterState)
    #: The area's polygon ``[[x, y], ...]`` (m), when the session was given one.
    area: list[list[float]] | None = None
    created_at: float = Field(default_factory=time.time)
    frames: int = 0
    accepted: int = 0
    rejected: int = 0
    #: What the last frame did to the filter (plain JSON), so that the same frame sent again
    #: (a client's or a proxy's retry) gets the same answer instead of a second filter step.
    last_step: dict[str, Any] | None = None
    last_frame_t: float | None = None  # the timestamp of that frame, s
    relocalisations: int = 0  # frames after the first that re-initialised the filter
    reverts: int = 0  # frames that took a re-localisation back
    #: The latest results, oldest first, one row per frame (:data:`TRAIL_FIELDS`), each kept as
    #: its JSON text: the store is the one place that sees every frame of every worker, so the
    #: live map reads it there, and strings keep the copy and the JSON round trip a record
    #: takes on every frame cheap (a deep copy of numbers in lists cost 4 x more).
    trail: list[str] = Field(default_factory=list)

    def remember(self, rows: list[list[float | None]]) -> None:
        """Append result rows to the trail, keeping the last :data:`TRAIL_LENGTH`."""
        self.trail.extend(orjson.dumps(row).decode() for row in rows)
        del self.trail[:-TRAIL_LENGTH]

    def trail_rows(self) -> list[list[float | None]]:
        rows: list[list[float | None]] = [orjson.loads(row) for row in self.trail]
        return rows


class SessionNotFound(KeyError):
    """No such session (never created, deleted, expired or evicted)."""


class StoreUnavailable(RuntimeError):
    """The session store cannot be reached now (Redis restarting, network down): retry soon."""

    #: Seconds a client should wait before trying again (the HTTP Retry-After).
    retry_after_s = 1


class SessionStore(Protocol):
    """What the app needs from a session store."""

    async def create(self, record: SessionRecord) -> None: ...
    async def get(self, session_id: str) -> SessionRecord: ...
    async def delete(self, session_id: str) -> bool: ...
    async def update(self, session_id: str, change: Callable[[SessionRecord], T]) -> T:
        """Apply ``change`` (which mutates the record) atomically; an exception aborts it."""
        ...

    async def sessions_of(self, owner: str | None, limit: int = 100) -> list[SessionRecord]:
        """The live sessions of ``owner`` (None: those made without an API key), the most
        recently used first, at most ``limit``; reading them keeps none of them alive."""
        ...

    async def count(self) -> int: ...
    async def ping(self) -> None: ...
    async def close(self) -> None: ...


class MemorySessionStore:
    """In-process store: an LRU ordered dict with idle expiry (single worker only)."""

    def __init__(
        self,
        max_sessions: int = 10_000,
        idle_s: float = 3600.0,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.max_sessions = max_sessions
        self.idle_s = idle_s
        self.clock = clock
        self._records: OrderedDict[str, tuple[float, SessionRecord]] = OrderedDict()

    def _expire(self) -> None:
        now = self.clock()
        while self._records:
            sid, (seen, _) = next(iter(self._records.items()))
            if now - seen <= self.idle_s:
                break
            del self._records[sid]
            log.info("session expired", extra={"session_id": sid})

    def _take(self, session_id: str) -> SessionRecord:
        self._expire()
        entry = self._records.get(session_id)
        if entry is None:
            raise SessionNotFound(session_id)
        self._records[session_id] = (self.clock(), entry[1])
        self._records.move_to_end(session_id)
        return entry[1]

    async def create(self, record: SessionRecord) -> None:
        self._expire()
        self._records[record.session_id] = (self.clock(), record)
        while len(self._records) > self.max_sessions:
            sid, _ = self._records.popitem(last=False)
            log.info("session evicted (LRU)", extra={"session_id": sid})

    async def get(self, session_id: str) -> SessionRecord:
        return self._take(session_id).model_copy(deep=True)

    async def delete(self, session_id: str) -> bool:
        return self._records.pop(session_id, None) is not None

    async def update(self, session_id: str, change: Callable[[SessionRecord], T]) -> T:
        # No await between read and write: atomic on the event loop. Work on a copy so that an
        # exception in ``change`` leaves the stored record untouched.
        record = self._take(session_id).model_copy(deep=True)
        result = change(record)
        self._records[session_id] = (self.clock(), record)
        return result

    async def sessions_of(self, owner: str | None, limit: int = 100) -> list[SessionRecord]:
        self._expire()
        found: list[SessionRecord] = []
        for _, record in reversed(self._records.values()):
            if len(found) >= limit:
                break
            if record.owner == owner:
                found.append(record.model_copy(deep=True))
        return found

    async def count(self) -> int:
        self._expire()
        return len(self._records)

    async def ping(self) -> None:
        return None

    async def close(self) -> None:
        self._records.clear()


class RedisSessionStore:
    """Redis store: one key per session, a sorted set of last-use times for the LRU cap, and
    one per owner (last create or update) to list an owner's sessions without a scan.

    A session is idle-expired by its last use in the sorted set, read with ``clock`` (wall time
    by default: every worker and replica must agree on it), so that tests can move time; the
    key's TTL (``idle_s`` too) only makes Redis reclaim what nobody reads any more.
    """

    def __init__(
        self,
        url: str,
        max_sessions: int = 10_000,
        idle_s: float = 3600.0,
        prefix: str = "hynn",
        clock: Callable[[], float] = time.time,
    ) -> None:
        import redis.asyncio as aioredis

        self.url = url
        self.max_sessions = max_sessions
        self.idle_s = idle_s
        self.prefix = prefix
        self.clock = clock
        self._redis = aioredis.Redis.from_url(url, decode_responses=False)
        self._index = f"{prefix}:sessions"

    def _key(self, session_id: str) -> str:
        return f"{self.prefix}:session:{session_id}"

    def _owner_key(self, owner: str | None) -> str:
        return f"{self.prefix}:owner:{owner or '-'}"  # owners are hex digests: '-' is no owner

    @asynccontextmanager
    async def _reachable(self) -> AsyncIterator[None]:
        """Redis's connection and timeout errors become :class:`StoreUnavailable`."""
        import redis.exceptions

        try:
            yield
        except (redis.exceptions.ConnectionError, redis.exceptions.TimeoutError) as exc:
            raise StoreUnavailable(f"session store unreachable: {exc}") from exc

    @property
    def _ttl_ms(self) -> int:
        return max(1, int(self.idle_s * 1000))

    def _expired(self, last_used: float | None, now: float) -> bool:
        return last_used is None or now - last_used > self.idle_s

    async def _create(self, record: SessionRecord) -> None:
        now = self.clock()
        async with self._redis.pipeline(transaction=True) as pipe:
            pipe.set(self._key(record.session_id), record.model_dump_json(), px=self._ttl_ms)
            pipe.zadd(self._index, {record.session_id: now})
            pipe.zadd(self._owner_key(record.owner), {record.session_id: now})
            pipe.pexpire(self._owner_key(record.owner), self._ttl_ms)
            pipe.zremrangebyscore(self._index, "-inf", now - self.idle_s)
            pipe.zcard(self._index)
            *_, size = await pipe.execute()
        excess = int(size) - self.max_sessions
        if excess > 0:
            evicted: list[Any] = await self._redis.zpopmin(self._index, excess)
            if evicted:
                await self._redis.delete(*(self._key(sid.decode()) for sid, _ in evicted))
                log.info("sessions evicted (LRU)", extra={"count": len(evicted)})

    async def _get(self, session_id: str) -> SessionRecord:
        now = self.clock()
        async with self._redis.pipeline(transaction=True) as pipe:  # one round trip
            pipe.zscore(self._index, session_id)
            pipe.getex(self._key(session_id), px=self._ttl_ms)
            pipe.zadd(self._index, {session_id: now}, xx=True)
            last_used, raw, _ = await pipe.execute()
        if raw is None or self._expired(last_used, now):
            await self.delete(session_id)  # expired: drop the key and its index entry
            raise SessionNotFound(session_id)
        return SessionRecord.model_validate_json(raw)

    async def _delete(self, session_id: str) -> bool:
        async with self._redis.pipeline(transaction=True) as pipe:
            pipe.get(self._key(session_id))
            pipe.delete(self._key(session_id))
            pipe.zrem(self._index, session_id)
            raw, removed, _ = await pipe.execute()
        if raw is not None:
            owner = SessionRecord.model_validate_json(raw).owner
            await self._redis.zrem(self._owner_key(owner), session_id)
        return bool(removed)

    async def _update(self, session_id: str, change: Callable[[SessionRecord], T]) -> T:
        import redis.exceptions

        key = self._key(session_id)
        for _ in range(50):
            async with self._redis.pipeline(transaction=True) as pipe:
                try:
                    await pipe.watch(key)
                    raw = await pipe.get(key)
                    now = self.clock()
                    if raw is None or self._expired(
                        await pipe.zscore(self._index, session_id), now
                    ):
                        raise SessionNotFound(session_id)
                    record = SessionRecord.model_validate_json(raw)
                    result = change(record)
                    pipe.multi()
                    pipe.set(key, record.model_dump_json(), px=self._ttl_ms)
                    pipe.zadd(self._index, {session_id: now})
                    pipe.zadd(self._owner_key(record.owner), {session_id: now})
                    pipe.pexpire(self._owner_key(record.owner), self._ttl_ms)
                    await pipe.execute()
                    return result
                except redis.exceptions.WatchError:
                    await asyncio.sleep(0)  # another worker wrote it first: read again
        raise RuntimeError(f"session {session_id} is under too much contention")

    async def _sessions_of(self, owner: str | None, limit: int) -> list[SessionRecord]:
        key, now = self._owner_key(owner), self.clock()
        async with self._redis.pipeline(transaction=True) as pipe:
            pipe.zremrangebyscore(key, "-inf", now - self.idle_s)
            pipe.zrevrange(key, 0, limit - 1)
            _, ids = await pipe.execute()
        if not ids:
            return []
        raws = await self._redis.mget([self._key(sid.decode()) for sid in ids])
        gone = [sid for sid, raw in zip(ids, raws, strict=True) if raw is None]
        if gone:  # evicted or expired meanwhile: their index entries go too
            await self._redis.zrem(key, *gone)
        return [SessionRecord.model_validate_json(raw) for raw in raws if raw is not None]

    async def _count(self) -> int:
        now = self.clock()
        async with self._redis.pipeline(transaction=True) as pipe:
            pipe.zremrangebyscore(self._index, "-inf", now - self.idle_s)
            pipe.zcard(self._index)
            _, size = await pipe.execute()
        return int(size)

    async def _ping(self) -> None:
        await self._redis.ping()

    # The store's interface: every call through :meth:`_reachable`.
    async def create(self, record: SessionRecord) -> None:
        async with self._reachable():
            await self._create(record)

    async def get(self, session_id: str) -> SessionRecord:
        async with self._reachable():
            return await self._get(session_id)

    async def delete(self, session_id: str) -> bool:
        async with self._reachable():
            return await self._delete(session_id)

    async def update(self, session_id: str, change: Callable[[SessionRecord], T]) -> T:
        async with self._reachable():
            return await self._update(session_id, change)

    async def sessions_of(self, owner: str | None, limit: int = 100) -> list[SessionRecord]:
        async with self._reachable():
            return await self._sessions_of(owner, limit)

    async def count(self) -> int:
        async with self._reachable():
            return await self._count()

    async def ping(self) -> None:
        async with self._reachable():
            await self._ping()

    async def close(self) -> None:
        await self._redis.aclose()


def open_store(url: str, max_sessions: int, idle_s: float) -> SessionStore:
    """``memory`` or a ``redis://`` / ``rediss://`` / ``unix://`` URL -> a store."""
    if url == "memory":
        return MemorySessionStore(max_sessions, idle_s)
    if url.startswith(("redis://", "rediss://", "unix://")):
        return RedisSessionStore(url, max_sessions, idle_s)
    raise ValueError(f"session store must be 'memory' or a redis:// URL, got {url!r}")
