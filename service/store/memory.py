"""The in-process session store: for one worker (``--workers 1``) and for tests."""

from __future__ import annotations

import logging
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field

from service.store.records import (
    IdempotencyConflict,
    OwnerPoll,
    SessionNotFound,
    SessionRecord,
    T,
    owner_key,
    quota_of,
    quota_refused,
    store_full,
)

log = logging.getLogger("service.store")


@dataclass
class _Entry:
    record: SessionRecord
    used: float  # the clock at its last create, get or update
    version: int  # the store's write counter at its last create or update
    idempotency: tuple[str, str] | None = None  # (owner, key) that names it


@dataclass
class _Owner:
    used: OrderedDict[str, None] = field(default_factory=OrderedDict)  # least recently used first
    written: OrderedDict[str, None] = field(default_factory=OrderedDict)  # oldest write first


class MemorySessionStore:
    """In-process store (single worker only): an LRU ordered dict with idle expiry, and per
    owner the same order and the write order, so that an owner's quota, eviction and listing
    cost that owner's sessions only."""

    def __init__(
        self,
        max_sessions: int = 10_000,
        idle_s: float = 3600.0,
        clock: Callable[[], float] = time.monotonic,
        max_sessions_per_key: int = 1_000,
        quota_policy: str = "evict",
    ) -> None:
        self.max_sessions = max_sessions
        self.idle_s = idle_s
        self.clock = clock
        self.max_sessions_per_key = max_sessions_per_key
        self.quota_policy = quota_policy
        self._records: OrderedDict[str, _Entry] = OrderedDict()  # least recently used first
        self._owners: dict[str, _Owner] = {}
        self._idempotency: dict[tuple[str, str], tuple[str, str]] = {}  # -> (fingerprint, id)
        self._version = 0

    def _forget(self, session_id: str) -> _Entry | None:
        entry = self._records.pop(session_id, None)
        if entry is None:
            return None
        key = owner_key(entry.record.owner)
        owner = self._owners[key]
        del owner.used[session_id]
        del owner.written[session_id]
        if not owner.used:
            del self._owners[key]
        if entry.idempotency is not None:
            self._idempotency.pop(entry.idempotency, None)
        return entry

    def _expire(self) -> None:
        now = self.clock()
        while self._records:
            sid, entry = next(iter(self._records.items()))
            if now - entry.used <= self.idle_s:
                break
            self._forget(sid)
            log.info("session expired", extra={"session_id": sid})

    def _touch(self, session_id: str, entry: _Entry, written: bool) -> None:
        entry.used = self.clock()
        self._records.move_to_end(session_id)
        owner = self._owners[owner_key(entry.record.owner)]
        owner.used.move_to_end(session_id)
        if written:
            self._version += 1
            entry.version = self._version
            owner.written.move_to_end(session_id)

    def _take(self, session_id: str) -> _Entry:
        self._expire()
        entry = self._records.get(session_id)
        if entry is None:
            raise SessionNotFound(session_id)
        self._touch(session_id, entry, written=False)
        return entry

    async def create(
        self, record: SessionRecord, idempotency_key: str | None = None, fingerprint: str = ""
    ) -> SessionRecord:
        self._expire()
        key = owner_key(record.owner)
        named = (key, idempotency_key) if idempotency_key is not None else None
        if named is not None and named in self._idempotency:
            seen, sid = self._idempotency[named]
            if seen != fingerprint:
                raise IdempotencyConflict(idempotency_key)
            return self._take(sid).record.clone()
        owner = self._owners.get(key)
        quota = quota_of(record.owner, self.max_sessions_per_key, self.max_sessions)
        excess = (len(owner.used) if owner else 0) - quota + 1
        if excess > 0 and self.quota_policy == "refuse":
            raise quota_refused(quota)
        if len(self._records) - max(0, excess) >= self.max_sessions:
            raise store_full(self.max_sessions)
        while owner is not None and excess > 0:  # the owner's own least recently used
            victim = next(iter(owner.used))
            self._forget(victim)
            log.info("session evicted (its key's quota)", extra={"session_id": victim})
            owner, excess = self._owners.get(key), excess - 1
        self._version += 1
        self._records[record.session_id] = _Entry(record, self.clock(), self._version, named)
        owner = self._owners.setdefault(key, _Owner())
        owner.used[record.session_id] = None
        owner.written[record.session_id] = None
        if named is not None:
            self._idempotency[named] = (fingerprint, record.session_id)
        return record

    async def get(self, session_id: str) -> SessionRecord:
        return self._take(session_id).record.clone()

    async def delete(self, session_id: str) -> bool:
        return self._forget(session_id) is not None

    async def update(self, session_id: str, change: Callable[[SessionRecord], T]) -> T:
        # No await between read and write: atomic on the event loop. Work on a copy so that an
        # exception in ``change`` leaves the stored record untouched (and records handed out
        # by poll_owner never change under their reader).
        entry = self._take(session_id)
        record = entry.record.clone()
        result = change(record)
        entry.record = record
        self._touch(session_id, entry, written=True)
        return result

    async def poll_owner(self, owner: str | None, limit: int, cursor: int | None) -> OwnerPoll:
        self._expire()
        live: list[str] = []
        changed: list[SessionRecord] = []
        mine = self._owners.get(owner_key(owner))
        for sid in reversed(mine.written) if mine else ():
            if len(live) >= limit:
                break
            entry = self._records[sid]
            live.append(sid)
            if cursor is None or entry.version > cursor:
                changed.append(entry.record)
        return OwnerPoll(live, changed, self._version)

    async def sessions_of(self, owner: str | None, limit: int = 100) -> list[SessionRecord]:
        return [r.clone() for r in (await self.poll_owner(owner, limit, None)).changed]

    async def count(self) -> int:
        self._expire()
        return len(self._records)

    async def ping(self) -> None:
        return None

    async def close(self) -> None:
        self._records.clear()
        self._owners.clear()
        self._idempotency.clear()
