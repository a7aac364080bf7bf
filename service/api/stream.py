"""``/stream``: one WebSocket per robot session; binary frames in, ``/locate``'s answers out.

The connection's query names the session (``session_id``; or ``model``/``array`` for stateless raw
estimates) and the features' ``layout``, as the binary ``/locate`` query does; ``X-API-Key`` is
checked as on HTTP, and a refused handshake answers the HTTP status (401, 403, 404, 422) with
``{"detail": ...}``. Each binary message is a :data:`wire.STREAM_HEADER` (timestamp and optional
odometry) followed by the float32 features of the binary ``/locate`` body. Each message gets one
text message back, in order: ``/locate``'s JSON plus ``seq`` (the message's index on the
connection), or ``{"seq", "status", "detail"}`` with HTTP's 4xx status and text; a bad frame never
closes the connection.

Limits: a message over :data:`WS_MAX_SIZE` (the largest valid one) closes the connection with
code 1009; every message is charged to the key's frame budget as it arrives (over it: a 429
answer for that message, which is not located); a key's handshakes are a token bucket (a
client reconnecting in a loop gets 429, held like the frames' refusals), and its open sockets
and the server's are capped at the handshake (429 / 503 with ``Retry-After``).

Frames a client sends without waiting queue up while the previous ones are located; the next
batch takes all that wait (one inference, the session's filter in order). Should the batch as
a whole be refused, its frames are located one by one, so each error belongs to its frame.
The protocol is described in ``docs/api.md``.
"""

from __future__ import annotations

import asyncio
import logging
import time
from dataclasses import dataclass, field
from typing import Any

import orjson
from fastapi import APIRouter, HTTPException, WebSocket, WebSocketDisconnect
from fastapi.responses import JSONResponse

from csi.features import FeatureLayout
from csi.geometry import N_ANTENNAS
from service.api.deps import AppState, get_caller
from service.api.locate_schemas import LocateMeta
from service.api.payloads import BYTES_PER_ANTENNA, Frame, PayloadError, octet_frame, octet_query
from service.locating import locate_frames, session_of
from service.quotas import Refused
from service.store.records import StoreUnavailable
from wire import (
    API_KEY_HEADER,
    ODOMETRY_FIELDS,
    STREAM_HEADER,
    StreamHeaderError,
    unpack_stream_header,
)

log = logging.getLogger("service.api.stream")
router = APIRouter()

_DENIAL = "websocket.http.response"  # the ASGI extension for an HTTP answer to a handshake

#: The largest message uvicorn reads (``ws_max_size``): the largest valid frame (the header and
#: every antenna's features), with a little slack. A bigger one is refused from its frame
#: header, before its payload is buffered, and closes the connection (1009).
WS_MAX_SIZE = STREAM_HEADER.size + N_ANTENNAS * BYTES_PER_ANTENNA + 1024
#: No permessage-deflate (``ws_per_message_deflate``): a message then costs the server what it
#: weighs on the wire, :data:`WS_MAX_SIZE` holds from the frame header (a compressed message is
#: only known to be too big once inflated), and float32 CSI gains little from deflate anyway.
WS_PER_MESSAGE_DEFLATE = False
#: Messages uvicorn's WebSocket implementation may hold for the app (``ws_max_queue``).
WS_MAX_QUEUE = 4
#: Messages waiting on one connection to be located. A robot has a frame or two in flight;
#: the bound caps a connection's memory at a few of :data:`WS_MAX_SIZE`, and a client that
#: outpaces inference waits (TCP backpressure) instead of queueing without end.
QUEUE_SIZE = 8


def parse_message(data: bytes, layout: FeatureLayout) -> Frame:
    """One binary message -> a frame, checked as the binary ``/locate`` body is."""
    try:
        timestamp, twist = unpack_stream_header(data)
    except StreamHeaderError as exc:
        raise PayloadError(str(exc)) from None
    odometry = None if twist is None else dict(zip(ODOMETRY_FIELDS, twist, strict=True))
    return octet_frame(data[STREAM_HEADER.size :], layout, timestamp, odometry)


def problem(exc: Exception) -> tuple[int, str]:
    """The HTTP status and text of an error, as the HTTP routes would answer it."""
    if isinstance(exc, HTTPException):
        return exc.status_code, str(exc.detail)
    if isinstance(exc, Refused):
        return exc.status, str(exc)
    if isinstance(exc, PayloadError):
        return exc.status, str(exc)
    if isinstance(exc, StoreUnavailable):
        return 503, str(exc)
    log.error("unhandled error on /stream", exc_info=exc)
    return 500, "internal error (logged)"


@dataclass
class _Message:
    seq: int
    received: float  # perf_counter when it arrived: the answer's latency starts here
    data: bytes | None  # None: a text message
    refused: Refused | None = None  # over the key's frame budget: answered, never located


@dataclass
class _Connection:
    """One accepted stream: who it is, what it names, and the frames waiting to be located."""

    websocket: WebSocket
    state: AppState
    caller: str | None
    meta: LocateMeta
    layout: FeatureLayout
    queue: asyncio.Queue[_Message | None] = field(default_factory=lambda: asyncio.Queue(QUEUE_SIZE))
    open: bool = True

    async def send(self, payload: dict[str, Any]) -> None:
        if not self.open:
            return
        try:
            body = orjson.dumps(payload, option=orjson.OPT_SERIALIZE_NUMPY).decode()
            await self.websocket.send_text(body)
        except (WebSocketDisconnect, RuntimeError, OSError):  # the client went away
            self.open = False

    async def answer(self) -> None:
        """Locate what waits, batch by batch, until the receiver puts ``None``."""
        limit = self.state.settings.max_batch_frames
        while True:
            first = await self.queue.get()
            if first is None:
                return
            batch = [first]
            while len(batch) < limit and not self.queue.empty():
                item = self.queue.get_nowait()
                if item is None:
                    await self._answer_batch(batch)
                    return
                batch.append(item)
            await self._answer_batch(batch)

    async def _answer_batch(self, batch: list[_Message]) -> None:
        if not self.open:  # nobody to answer: drop the frames unlocated
            return
        outcome: dict[int, dict[str, Any] | Exception] = {}
        frames: dict[int, Frame] = {}
        for m in batch:
            if m.refused is not None:
                outcome[m.seq] = m.refused
                continue
            try:
                if m.data is None:
                    raise PayloadError("/stream reads binary messages (header + float32 features)")
                frames[m.seq] = parse_message(m.data, self.layout)
            except PayloadError as exc:
                outcome[m.seq] = exc
        if frames:
            outcome.update(await self._locate(frames))
        for m in batch:
            result = outcome[m.seq]
            if isinstance(result, Exception):
                status, detail = problem(result)
                await self.send({"seq": m.seq, "status": status, "detail": detail})
            else:
                result["latency_ms"] = (time.perf_counter() - m.received) * 1000.0
                await self.send(result)

    async def _locate(self, frames: dict[int, Frame]) -> dict[int, dict[str, Any] | Exception]:
        """All frames at once; if that is refused and there are several, each on its own,
        unless the server refused them (a limit, the store): each would only be refused again."""
        try:
            self.state.in_flight += 1  # a hint for the micro-batchers, as an HTTP request is
            try:
                served, results = await locate_frames(
                    self.state, self.caller, self.meta, list(frames.values())
                )
            finally:
                self.state.in_flight -= 1
        except Exception as exc:
            if isinstance(exc, Refused | StoreUnavailable):
                self.state.metrics.refused(
                    exc.reason if isinstance(exc, Refused) else "store_unavailable", len(frames)
                )
                return dict.fromkeys(frames, exc)
            if len(frames) == 1:
                return dict.fromkeys(frames, exc)
            out: dict[int, dict[str, Any] | Exception] = {}
            for seq, frame in frames.items():
                out.update(await self._locate({seq: frame}))
            return out
        for seq, result in zip(frames, results, strict=True):
            result.update(
                model_id=served.model_id,
                model_version=served.version,
                session_id=self.meta.session_id,
                seq=seq,
            )
        return dict(zip(frames, results, strict=True))

    async def receive(self) -> None:
        """Queue every message (waiting while the queue is full) until the client leaves; each
        is charged to the key's frame budget here, as it arrives, so a refused one is never
        parsed or located (its 429 still comes in order, and the socket is read again after
        the key's refusal hold)."""
        seq = 0
        budget, metrics = self.state.frame_budget, self.state.metrics
        try:
            while True:
                message = await self.websocket.receive()
                if message["type"] == "websocket.disconnect":
                    return
                item = _Message(seq, time.perf_counter(), message.get("bytes"))
                try:
                    budget.charge(self.caller, 1)
                except Refused as exc:
                    metrics.refused(exc.reason)
                    item.data, item.refused = None, exc
                    if self.caller is not None:  # the socket's next message waits, unread
                        await self.state.held_refusals.hold(self.caller)
                await self.queue.put(item)
                seq += 1
        finally:
            self.open = False
            await self.queue.put(None)


async def _refuse(
    websocket: WebSocket, status: int, detail: str, headers: dict[str, str] | None = None
) -> None:
    """Answer the handshake with the HTTP status, or (a server without the denial extension)
    accept and close at once with code 4000 + status and the text as the reason."""
    if _DENIAL in websocket.scope.get("extensions", {}):
        await websocket.send_denial_response(JSONResponse({"detail": detail}, status, headers))
        return
    await websocket.accept()
    await websocket.close(code=4000 + status, reason=detail[:120])


@router.websocket("/stream")
async def stream(websocket: WebSocket) -> None:
    """One robot's frames over a WebSocket (see the module docstring and docs/api.md)."""
    state: AppState = websocket.app.state.hynn
    try:
        caller = await get_caller(state, websocket.headers.get(API_KEY_HEADER))
        meta, layout = octet_query(websocket.query_params)
        if meta.session_id is not None:
            await session_of(state, meta.session_id, caller)
        state.stream_opens.charge(caller)  # a client reconnecting in a loop is refused
        state.streams.acquire(caller)  # the last check: nothing to release when one fails
    except Refused as exc:
        state.metrics.refused(exc.reason)
        if caller is not None and exc.reason == state.stream_opens.reason:
            await state.held_refusals.hold(caller)
        await _refuse(websocket, exc.status, str(exc), {"Retry-After": exc.retry_after})
        return
    except (HTTPException, PayloadError, StoreUnavailable) as exc:
        await _refuse(websocket, *problem(exc))
        return
    try:
        await websocket.accept()
        connection = _Connection(websocket, state, caller, meta, layout)
        worker = asyncio.create_task(connection.answer())
        try:
            await connection.receive()
        finally:
            await worker
    finally:
        state.streams.release(caller)
