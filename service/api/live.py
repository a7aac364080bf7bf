"""The live map's feed: one poll of the session store per owner, fanned out as events.

The store is the one place that sees every frame of every worker and replica (each session's record
keeps a short trail of its latest results), so a feed served by any worker shows every robot of its
caller. The owner's poller (:class:`~service.api.live_hub.LiveHub`) reads only what changed,
whatever the number of feeds. Each feed keeps what it has sent: per session, the rows of its
trail that this connection has not sent yet and its counters, and the sessions that ended (deleted,
expired, or no longer among the ``limit`` most recently used). A feed that falls behind reads the
latest state when it catches up (its wake-up is one flag, never a queue), and a feed ends after
``live_max_lifetime_s`` with an ``end`` event (the page reconnects).

The events are Server-Sent Events, which a page reads with ``fetch()`` (so that it can send the
``X-API-Key`` header, which ``EventSource`` cannot).
"""

from __future__ import annotations

import asyncio
import contextlib
import time
from collections.abc import AsyncGenerator
from typing import Any

import orjson

from csi.geometry import SQUARES_MM, array_geometry
from service.api.deps import AppState
from service.api.live_hub import OwnerView, Seen
from service.store.records import TRAIL_FIELDS, TRAIL_FLAGS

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
    for served in state.models.current():
        m = served.model.manifest
        xy = array_geometry(m.array).positions_mm[m.antenna_indices, :2] / 1000.0
        models[served.model_id] = {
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


def session_update(seen: Seen, after_seq: int) -> dict[str, Any]:
    """A session's counters and the trail rows past ``after_seq``; ``skipped``: frames that
    left the trail before this feed saw them."""
    record = seen.record
    rows = [row for row in seen.rows if (row[0] or 0) > after_seq]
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
        # an mcl session's latest cloud points (m), the map draws them
        "cloud": (record.last_step or {}).get("cloud"),
        "rows": rows,
        "skipped": max(0, first - after_seq - 1) if rows else 0,
    }


async def feed(
    state: AppState, owner: str | None, interval_s: float, limit: int
) -> AsyncGenerator[bytes, None]:
    """``map`` once, then an ``update`` event whenever the owner's poller finds something new:
    the sessions with new rows (``sessions``) and those that ended (``ended``); the first one
    has every live session, so a page that reconnects ends the rest. An unreachable
    store is an ``error`` event (the poller keeps trying); after the feed's lifetime an ``end``
    event, and the stream closes."""
    hub = state.live
    interval_s, limit = hub.bounded(interval_s, limit)
    lifetime = state.settings.live_max_lifetime_s
    world = map_of(state) | {"interval": interval_s, "limit": limit, "lifetime_s": lifetime}
    yield event("map", world)
    sent: dict[str, int] = {}  # session -> the last trail row's seq this feed sent
    ends = time.monotonic() + lifetime
    quiet_since = last_update = time.monotonic()
    updated = False  # this feed sent its first update (every live session)
    with hub.subscribe(owner, interval_s, limit) as sub:
        view = hub.view(owner)
        while True:
            now = time.monotonic()
            if now >= ends:
                yield event("end", {"detail": f"a feed lasts {lifetime:g} s: reconnect"})
                return
            if not sub.wake.is_set():
                with contextlib.suppress(TimeoutError):
                    async with asyncio.timeout(min(ends, quiet_since + HEARTBEAT_S) - now):
                        await sub.wake.wait()
            if not sub.wake.is_set():
                if time.monotonic() - quiet_since >= HEARTBEAT_S:
                    yield b": still here\n\n"
                    quiet_since = time.monotonic()
                continue
            wait = last_update + interval_s - time.monotonic()
            if wait > 0:  # at most one event per interval this feed asked for
                await asyncio.sleep(wait)
            sub.wake.clear()
            if view.error is not None:
                yield event("error", {"detail": str(view.error)})
                last_update = quiet_since = time.monotonic()
                continue
            message = _changes(view, sent, limit)
            if message is None and not updated:  # the first one even if empty: the page then
                message = {"time": time.time(), "sessions": [], "ended": []}  # knows who is gone
            if message is not None:
                yield event("update", message)
                updated = True
                last_update = quiet_since = time.monotonic()


def _changes(view: OwnerView, sent: dict[str, int], limit: int) -> dict[str, Any] | None:
    """What this feed has not sent yet of ``view`` (updating ``sent``), or None."""
    live = view.live[:limit]
    changed = []
    for sid in live:
        seen = view.seen[sid]
        last = sent.get(sid)
        newest = seen.newest
        if last is None or newest > last:
            changed.append(session_update(seen, last or 0))
            sent[sid] = newest
    shown = set(live)
    ended = [sid for sid in sent if sid not in shown]
    for sid in ended:
        del sent[sid]
    if not changed and not ended:
        return None
    return {"time": time.time(), "sessions": changed, "ended": ended}
