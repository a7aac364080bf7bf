"""The live map: ``/ui`` (a static page shipped in the package) and its feed ``/live``.

The page is plain HTML, CSS and JavaScript under ``service/static/`` (no build step, nothing
from a CDN: it works offline). It reads ``/live`` with ``fetch()``, sending the API key it is
given in the ``X-API-Key`` header, never in the URL (which would land in access logs).
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

from fastapi import APIRouter, HTTPException, Query
from fastapi.responses import HTMLResponse, Response, StreamingResponse

from service.deps import Caller, State
from service.live import feed
from service.schemas import Problem

router = APIRouter()

STATIC = Path(__file__).with_name("static")
#: The page's files beside index.html, with their media types (nothing else is served).
ASSETS = {"map.js": "text/javascript", "map.css": "text/css"}


@router.get("/ui", response_class=HTMLResponse, summary="The live map (an HTML page)")
async def ui() -> HTMLResponse:
    """The dataset's area and every active session of the caller (raw fixes, filtered track,
    covariance ellipse, rejected fixes, re-localisations) with a table of model, frames, rate
    and latency, updating live. The page asks for the API key when the server wants one."""
    return HTMLResponse((STATIC / "index.html").read_text())


@router.get("/ui/{asset}", include_in_schema=False)
async def ui_asset(asset: str) -> Response:
    media_type = ASSETS.get(asset)
    if media_type is None:
        raise HTTPException(404, f"no such file of the live map: {asset!r}")
    return Response((STATIC / asset).read_bytes(), media_type=media_type)


_FEED_DOC = """Server-Sent Events of the caller's sessions, read from the session store every
`interval` seconds (so every worker's and replica's frames show):

* `map` once: `squares` (the dataset's four squares, `[x0, y0, x1, y1]` m), `models` (per model:
  array, antenna count, antenna positions `[[x, y], ...]` m), and the names of a trail row's
  fields (`trail_fields`) and flag bits (`trail_flags`);
* `update` when something changed: `sessions` (per session with new results: model, counters,
  area, `rows`: the new trail rows, `skipped`: frames that left the trail before this feed saw
  them) and `ended` (session ids gone since the last update);
* `error` when the session store is unreachable (the feed keeps polling).

A key sees only its own sessions; a server without keys shows every session. Send the key in
the `X-API-Key` header (read the stream with `fetch()`: `EventSource` cannot send headers)."""


@router.get(
    "/live",
    response_class=StreamingResponse,
    summary="The live map's feed (Server-Sent Events)",
    description=_FEED_DOC,
    responses={
        200: {
            "description": "An endless stream of events.",
            "content": {"text/event-stream": {"schema": {"type": "string"}}},
        },
        401: {"model": Problem, "description": "Missing or wrong API key."},
        422: {"model": Problem, "description": "Invalid query: the message says what to fix."},
    },
)
async def live(
    state: State,
    caller: Caller,
    interval: Annotated[
        float, Query(ge=0.05, le=10.0, description="Seconds between two polls of the store.")
    ] = 0.25,
    limit: Annotated[
        int, Query(ge=1, le=500, description="At most this many sessions, latest first.")
    ] = 50,
) -> StreamingResponse:
    headers = {"Cache-Control": "no-store", "X-Accel-Buffering": "no"}  # nginx: pass it on
    return StreamingResponse(
        feed(state, caller, interval, limit), media_type="text/event-stream", headers=headers
    )
