"""Operators' routes of every server: liveness, readiness and the Prometheus exposition."""

from __future__ import annotations

from fastapi import APIRouter, Response
from fastapi.responses import JSONResponse
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest

from service.api.deps import State
from service.api.schemas import Problem
from service.store.records import StoreUnavailable

router = APIRouter()


@router.get("/healthz")
async def healthz() -> dict[str, str]:
    """Liveness: the process answers."""
    return {"status": "ok"}


@router.get("/readyz", responses={503: {"model": Problem, "description": "Not ready yet."}})
async def readyz(state: State) -> Response:
    """Readiness: every bundle loaded and warmed up. The session store's state is in the body
    (``session_store``: ``ok`` or ``unavailable``) but does not make it 503: stateless /locate
    still serves while the store is down, and session routes answer 503 themselves."""
    if not state.ready:
        return JSONResponse(
            {"detail": state.load_error or "models are still loading"}, status_code=503
        )
    store = "ok"
    try:
        await state.store.ping()
    except StoreUnavailable:
        store = "unavailable"
    return JSONResponse({"status": "ready", "models": state.models.ids(), "session_store": store})


@router.get("/metrics", response_class=Response)
async def metrics(state: State) -> Response:
    """Prometheus exposition (in a replica of several workers, all of them: its sums); an
    unreachable store is counted (its alert), never a failed scrape."""
    try:
        state.metrics.sessions.set(await state.store.count())
    except StoreUnavailable:
        state.metrics.refused("store_unavailable")
    return Response(generate_latest(state.metrics.exposition), media_type=CONTENT_TYPE_LATEST)
