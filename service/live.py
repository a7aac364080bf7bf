"""The live map's feed: the session store polled a few times a second, what is new as events.

The store is the one place that sees every frame of every worker and replica (each session's
record keeps a short trail of its latest results), so a feed served by any worker shows every
robot of its caller. Each poll sends, per session, the rows of its trail that this connection
has not sent yet and its counters, and names the sessions that ended (deleted, expired, or no
longer among the ``limit`` most recently used). The events are Server-Sent Events, which a page
reads with ``fetch()`` (so that it can send the ``X-API-Key`` header, which ``EventSource``
cannot).
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import AsyncIterator
from typing import Any

import orjson

from csi.geometry import SQUARES_MM, array_geometry
from service.deps import AppState
from service.sessions import TRAIL_FIELDS, TRAIL_FLAGS, SessionRecord, StoreUnavailable

log = logging.getLogger("service.live")

#: A comment line this often when nothing changes, so that proxies keep the connection open.
HEARTBEAT_S = 15.0


def event(name: str, data: Any) -> bytes:
    """One Server-Sent Event: its name and a JSON payload on one ``data:`` line."""
    return b"event: " + name.encode() + b"\ndata: " + orjson.dumps(data) + b"\n\n"


def map_of(state: AppState) -> dict[str, Any]:
    """What the page draws under the sessions: the dataset's area (the four squares its
    positions were recorded over: bundles record no extent of their own) and, per model, the
    base-station antennas it listens to. Metres, the dataset frame."""
    models = {}
    for model in state.models.values():
        m = model.manifest
        xy = array_geometry(m.array).positions_mm[m.antenna_indices, :2] / 1000.0
        models[model.model_id] = {
            "array": m.array,
            "n_antennas": m.n_antennas,
            "antennas": xy.round(4).tolist(),
        }
    squares = [[x0 / 1000, y0 / 1000, x1 / 1000, y1 / 1000] for (x0, x1), (y0, y1) in SQUARES_MM]
    return {
        "squares": squares,
        "models": models,
        "trail_fields": TRAIL_FIELDS,
        "trail_flags": TRAIL_FLAGS,
    }


def session_update(record: SessionRecord, after_seq: int) -> dict[str, Any]:
    """A session's counters and the trail rows past ``after_seq``; ``skipped``: frames that
    left the trail before this feed saw them."""
    rows = [row for row in record.trail_rows() if (row[0] or 0) > after_seq]
    first = int(rows[0][0] or 0) if rows else record.frames + 1
    return {
        "session_id": record.session_id,
        "model_id": record.model_id,
        "kalman": record.kalman_enabled,
        "created_at": record.created_at,
        "frames": record.frames,
        "accepted": record.accepted,
        "rejected": record.rejected,
        "relocalisations": record.relocalisations,
        "reverts": record.reverts,
        "area": record.area,
        "rows": rows,
        "skipped": max(0, first - after_seq - 1) if rows else 0,
    }


def _seq(row: str) -> int:
    """A stored trail row's frame number: its first field."""
    return int(float(row[1 : row.index(",")]))


async def feed(
    state: AppState, owner: str | None, interval_s: float, limit: int
) -> AsyncIterator[bytes]:
    """``map`` once, then an ``update`` event whenever a poll finds something new: the
    sessions with new rows (``sessions``) and those that ended (``ended``). An unreachable
    store is an ``error`` event, and the feed keeps polling."""
    yield event("map", map_of(state))
    sent: dict[str, int] = {}  # session -> the last trail row's seq this feed sent
    quiet_since = time.monotonic()
    while True:
        try:
            records = await state.store.sessions_of(owner, limit)
        except StoreUnavailable as exc:
            yield event("error", {"detail": str(exc)})
            await asyncio.sleep(max(interval_s, exc.retry_after_s))
            continue
        changed = []
        for record in records:
            last = sent.get(record.session_id)
            newest = _seq(record.trail[-1]) if record.trail else 0
            if last is None or newest > last:
                changed.append(session_update(record, last or 0))
                sent[record.session_id] = newest
        live = {r.session_id for r in records}
        ended = [sid for sid in sent if sid not in live]
        for sid in ended:
            del sent[sid]
        if changed or ended:
            yield event("update", {"time": time.time(), "sessions": changed, "ended": ended})
            quiet_since = time.monotonic()
        elif time.monotonic() - quiet_since > HEARTBEAT_S:
            yield b": still here\n\n"
            quiet_since = time.monotonic()
        await asyncio.sleep(interval_s)
