"""A robot's session as stored, and what every session store promises.

A session is a small JSON-serialisable record (the filter state is plain lists), so both stores
(:mod:`service.store.memory`, :mod:`service.store.redis`) hold the same thing. Every store bounds
its memory: at most ``max_sessions`` records of all API keys together (then a new one is
refused, 503) and ``max_sessions_per_key`` of one key (then that key's own least recently used
session is evicted, or the new one refused: 429), and none idle for longer than ``idle_s``; one
key's sessions never evict another's. Frames of one session are applied with an atomic
read-modify-write, so two workers never interleave one robot's frames. The live feed polls an
owner's sessions by write version (:meth:`SessionStore.poll_owner`).
"""

from __future__ import annotations

import pickle
import secrets
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol, TypeVar

import orjson
from pydantic import BaseModel, Field

from service.quotas import ANONYMOUS, Refused
from service.tracking.config import KalmanConfig
from service.tracking.state import FilterState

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
    #: The version of the model the session is pinned to (``model_id@model_version``). None:
    #: a record stored before versions, served by the current version and pinned to the one
    #: that serves its next frame or reset.
    model_version: str | None = None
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
    last_frame_digest: str | None = None  # and a digest of its features and odometry
    relocalisations: int = 0  # frames after the first that re-initialised the filter
    reverts: int = 0  # frames that took a re-localisation back
    #: The latest results, oldest first, one row per frame (:data:`TRAIL_FIELDS`), each kept as
    #: its JSON text: the store is the one place that sees every frame of every worker, so the
    #: live map reads it there, and strings keep the copy and the JSON round trip a record
    #: takes on every frame cheap (docs/measurements.md#what-the-live-maps-trail-costs-per-frame).
    trail: list[str] = Field(default_factory=list)

    def clone(self) -> SessionRecord:
        """A deep copy, by a pickle round trip: the record is plain data, and this costs about a
        third of ``model_copy(deep=True)`` (``copy.deepcopy``), which the memory store pays twice
        on every session frame."""
        copy: SessionRecord = pickle.loads(pickle.dumps(self, pickle.HIGHEST_PROTOCOL))
        return copy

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
    """The session store cannot serve now (unreachable, too slow, out of memory, restarting):
    retry soon. Its message names the reason only, never a host, a command or a record."""

    #: Seconds a client should wait before trying again (the HTTP Retry-After).
    retry_after_s = 1


class IdempotencyConflict(ValueError):
    """An ``Idempotency-Key`` already used by this owner for a different request."""


@dataclass(frozen=True)
class OwnerPoll:
    """One poll of an owner's sessions (:meth:`SessionStore.poll_owner`)."""

    #: Ids of the owner's live sessions, the most recently written first, at most ``limit``.
    live: list[str]
    #: The records among ``live`` written after the cursor given (all of them for None). They
    #: may be the store's own objects: read-only.
    changed: list[SessionRecord]
    #: What to pass to the next poll.
    cursor: int


class SessionStore(Protocol):
    """What the app needs from a session store."""

    async def create(
        self, record: SessionRecord, idempotency_key: str | None = None, fingerprint: str = ""
    ) -> SessionRecord:
        """Store a new session, or with an ``idempotency_key`` this owner already used for a
        live session, return that one instead (:class:`IdempotencyConflict` when its
        ``fingerprint`` of the request differs). Raises :class:`Refused`: 429 for the owner's
        quota under the 'refuse' policy, 503 when the store holds ``max_sessions``."""
        ...

    async def get(self, session_id: str) -> SessionRecord: ...
    async def delete(self, session_id: str) -> bool: ...
    async def update(self, session_id: str, change: Callable[[SessionRecord], T]) -> T:
        """Apply ``change`` (which mutates the record) atomically; an exception aborts it."""
        ...

    async def poll_owner(self, owner: str | None, limit: int, cursor: int | None) -> OwnerPoll:
        """The live sessions of ``owner`` (None: those made without an API key) and those
        written since ``cursor``; it costs the owner's sessions, never all of them, and
        reading keeps none of them alive."""
        ...

    async def sessions_of(self, owner: str | None, limit: int = 100) -> list[SessionRecord]:
        """Copies of ``owner``'s live sessions, the most recently written first, at most
        ``limit``."""
        ...

    async def count(self) -> int: ...
    async def ping(self) -> None: ...
    async def close(self) -> None: ...


def owner_key(owner: str | None) -> str:
    return owner or ANONYMOUS  # owners are hex digests: '-' is no owner


def quota_of(owner: str | None, per_key: int, total: int) -> int:
    """The sessions ``owner`` may hold: a key its quota; requests without a key (a server with
    no keys is one tenant) the whole store."""
    return per_key if owner is not None else total


def quota_refused(per_key: int) -> Refused:
    return Refused(
        429,
        "session_quota",
        f"this API key has {per_key} live sessions, its quota: delete one or let one expire",
        5.0,
    )


def store_full(max_sessions: int) -> Refused:
    return Refused(
        503,
        "sessions",
        f"the server holds {max_sessions} live sessions, its most; retry later",
        5.0,
    )
