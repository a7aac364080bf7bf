"""The live map: ``/ui`` (a static page shipped in the package) and its feed ``/live``.

The page is plain HTML, CSS and JavaScript under ``service/api/static/`` (no build step, nothing
from a CDN: it works offline). It reads ``/live`` with ``fetch()``, sending the API key it is
given in the ``X-API-Key`` header, never in the URL (which would land in access logs).
"""

from __future__ import annotations

from collections.abc import AsyncGenerator, Callable
from pathlib import Path
from typing import Annotated, Any

from fastapi import APIRouter, HTTPException, Query
from fastapi.responses import HTMLResponse, Response, StreamingResponse
from starlette.types import Receive, Scope, Send

from service.api.deps import Caller, State
from service.api.live import feed
from service.api.schemas import Problem

router = APIRouter()

STATIC = Path(__file__).with_name("static")
#: The page's files beside index.html, with their media types (nothing else is served).
ASSETS = {"map.js": "text/javascript", "health.js": "text/javascript", "map.css": "text/css"}


@router.get("/ui", response_class=HTMLResponse, summary="The live map (an HTML page)")
async def ui() -> HTMLResponse:
    """The dataset's area and every active session of the caller (raw fixes, filtered track,
    covariance ellipse, rejected fixes, re-localisations) with a table of model, frames, rate
    and latency, and each model's health (``GET /models``: its live calibration beside its
    test figures), updating live. The page asks for the API key when the server wants one."""
    return HTMLResponse((STATIC / "index.html").read_text())


@router.get("/ui/{asset}", include_in_schema=False)
async def ui_asset(asset: str) -> Response:
    media_type = ASSETS.get(asset)
    if media_type is None:
        raise HTTPException(404, f"no such file of the live map: {asset!r}")
    return Response((STATIC / asset).read_bytes(), media_type=media_type)


_FEED_DOC = """Server-Sent Events of the caller's sessions. The server reads the session store
once per key for all of that key's feeds (so every worker's and replica's frames show), at the
shortest `interval` its feeds asked for, and sends a feed at most one event per its `interval`:

* `map` once: `squares` (the dataset's four squares, `[x0, y0, x1, y1]` m), `models` (per model:
  array, antenna count, antenna positions `[[x, y], ...]` m), the names of a trail row's
  fields (`trail_fields`) and flag bits (`trail_flags`), and this feed's `interval`, `limit`
  and `lifetime_s` as the server bounded them;
* `update` when something changed, and always once first: `sessions` (per session with new
  results: model, counters, area, `rows`: the new trail rows, `skipped`: frames that left the
  trail before this feed saw them; the first update has every live session) and `ended`
  (session ids gone since the last update);
* `error` when the session store is unreachable (the feed keeps polling);
* `end` when the feed has lasted the server's `HYNN_LIVE_MAX_LIFETIME_S`: the stream closes,
  reconnect (the new feed sends every session's trail again).

The server bounds every feed: an `interval` under its `HYNN_LIVE_MIN_INTERVAL_S` is raised to
it, a `limit` over its `HYNN_LIVE_MAX_LIMIT` is lowered to it, and a key may hold
`HYNN_MAX_FEEDS_PER_KEY` open feeds (then 429), the server `HYNN_MAX_FEEDS` (then 503), both
with `Retry-After`.

A key sees only its own sessions; a server without keys shows every session. Send the key in
the `X-API-Key` header (read the stream with `fetch()`: `EventSource` cannot send headers)."""


class FeedResponse(StreamingResponse):
    """A feed's stream that, however it ends (its lifetime, the client gone, the server
    stopping), closes its generator (which ends its subscription) and gives its slot back."""

    def __init__(
        self, content: AsyncGenerator[bytes, None], release: Callable[[], None], **kw: Any
    ) -> None:
        super().__init__(content, media_type="text/event-stream", **kw)
        self._content = content
        self._release = release

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        try:
            await super().__call__(scope, receive, send)
        finally:
            try:
                await self._content.aclose()
            finally:
                self._release()


@router.get(
    "/live",
    response_class=StreamingResponse,
    summary="The live map's feed (Server-Sent Events)",
    description=_FEED_DOC,
    responses={
        200: {
            "description": "A stream of events, until the feed's lifetime ends.",
            "content": {"text/event-stream": {"schema": {"type": "string"}}},
        },
        401: {"model": Problem, "description": "Missing or wrong API key."},
        422: {"model": Problem, "description": "Invalid query: the message says what to fix."},
        429: {
            "model": Problem,
            "description": "This key has its most open feeds: close one (see `Retry-After`).",
        },
        503: {
            "model": Problem,
            "description": "The server has its most open feeds: retry after `Retry-After`.",
        },
    },
)
async def live(
    state: State,
    caller: Caller,
    interval: Annotated[
        float,
        Query(
            ge=0.05,
            le=10.0,
            description="Seconds between two polls of the store, so at least between two "
            "events (raised to the server's minimum).",
        ),
    ] = 0.25,
    limit: Annotated[
        int,
        Query(
            ge=1,
            le=500,
            description="At most this many sessions, latest first (lowered to the server's "
            "maximum).",
        ),
    ] = 50,
) -> StreamingResponse:
    state.feeds.acquire(caller)  # Refused (429/503) here: before the stream starts
    headers = {"Cache-Control": "no-store", "X-Accel-Buffering": "no"}  # nginx: pass it on
    return FeedResponse(
        feed(state, caller, interval, limit),
        release=lambda: state.feeds.release(caller),
        headers=headers,
    )
