"""The FastAPI application: ``create_app(settings)`` builds it, its lifespan loads the bundles.

Loading, verifying and warming the models happens in the background after start-up, so
``/healthz`` answers at once and ``/readyz`` turns 200 only when every bundle is loaded and warmed
up (``POST /admin/models/reload`` loads new versions later, :mod:`service.inference.loading`).
Everything a route needs comes through dependencies (:func:`get_state`, :func:`get_caller`),
never globals.
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from typing import Any

from fastapi import FastAPI, HTTPException, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from fastapi.routing import APIRoute
from starlette.requests import ClientDisconnect

from service.api.admin import follow_replica, publish_versions
from service.api.admin import router as admin_router
from service.api.admission import AdmissionGate, BodyLimitMiddleware
from service.api.deps import AppState
from service.api.direct_route import DirectDispatch, DirectRoute
from service.api.health import router as health_router
from service.api.openapi import openapi_schema
from service.api.payloads import PayloadError
from service.api.routes import router
from service.api.stream import router as stream_router
from service.api.ui import router as ui_router
from service.observability import MetricsMiddleware
from service.quotas import Refused
from service.settings import Settings
from service.store import open_store
from service.store.records import SessionStore, StoreUnavailable

log = logging.getLogger("service.app")


async def _load_models(state: AppState) -> None:
    """Load, verify and warm up every bundle, each behind a batcher of its own."""
    try:
        await state.loader.load_all()
        state.ready = True
        publish_versions(state)
    except Exception as exc:  # a broken bundle keeps the service alive but not ready
        state.load_error = f"{type(exc).__name__}: {exc}"
        log.error("model loading failed", extra={"error": state.load_error})


def create_app(settings: Settings | None = None, store: SessionStore | None = None) -> FastAPI:
    """Build the app; models load in the background once it starts."""
    settings = settings or Settings()

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        state: AppState = app.state.hynn
        loader = asyncio.create_task(_load_models(state))
        replica, follower = state.loader.replica, None
        if replica is not None:  # one of a replica's workers: it follows the others' reloads
            follower = asyncio.create_task(follow_replica(state, replica))
        try:
            yield
        finally:
            loader.cancel()
            if follower is not None:
                follower.cancel()
            if replica is not None:
                replica.forget(replica.pid)
            await state.loader.close()
            await state.live.close()  # its pollers read the store
            await state.store.close()

    app = FastAPI(
        title="HyNN-Locate",
        version="0.1.0",
        summary="Indoor robot localisation from Massive-MIMO CSI, with per-robot Kalman filtering.",
        description="Besides these HTTP routes, `GET /stream` upgrades to a WebSocket: one robot "
        "session's binary frames in, the answers of /locate out in order. OpenAPI cannot describe "
        "it: its protocol is in docs/api.md, section 'The /stream WebSocket'.",
        lifespan=lifespan,
        # /metrics is the service's telemetry; FastAPI's OpenTelemetry hook looked up the global
        # providers (reading os.environ) on every request (docs/measurements.md, the server's
        # time by stage, ``benchmarks/profile_service.py``).
        telemetry={"tracing": False, "metrics": False, "logs": False},
    )
    state = AppState(
        settings=settings,
        store=store or open_store(settings),
    )
    app.state.hynn = state
    app.openapi = lambda: openapi_schema(app)  # type: ignore[method-assign]
    app.include_router(router)
    app.include_router(health_router)  # /healthz, /readyz, /metrics
    app.include_router(admin_router)  # POST /admin/models/reload, behind the admin keys
    app.include_router(stream_router)  # WebSocket /stream: not in OpenAPI, see the description
    app.include_router(ui_router)  # the live map
    if settings.direct_routes:  # the innermost middleware: /locate without per-request layers
        direct = [DirectRoute(_api_route(path), "POST") for path in DIRECT_PATHS]
        app.add_middleware(DirectDispatch, routes=direct, handlers=app.exception_handlers)
    # The last added is the outermost: metrics count what the body limit refuses, too.
    app.add_middleware(
        BodyLimitMiddleware,
        limits={"/locate": settings.max_frame_body_bytes, "/locate/batch": settings.max_body_bytes},
        default=settings.max_small_body_bytes,
    )
    gated = [(_api_route(path), "frame_budget") for path in (*DIRECT_PATHS, ODOMETRY_PATH)]
    gated.append((_api_route("/sessions"), "creation_budget"))
    app.add_middleware(AdmissionGate, state=state, gated=gated)
    app.add_middleware(MetricsMiddleware, metrics=state.metrics, access_log=settings.access_log)
    _install_error_handlers(app)
    return app


#: The hot routes (every frame of every robot), served by :class:`DirectDispatch`.
DIRECT_PATHS = ("/locate", "/locate/batch")
ODOMETRY_PATH = "/sessions/{session_id}/odometry"


def _api_route(path: str, method: str = "POST") -> APIRoute:
    return next(
        r
        for r in router.routes
        if isinstance(r, APIRoute) and r.path == path and method in (r.methods or ())
    )


def create_app_from_env() -> FastAPI:
    """Factory for ``uvicorn --factory`` workers: settings from ``HYNN_*`` variables."""
    import logging.config

    from service.logs import log_config

    settings = Settings()
    logging.config.dictConfig(log_config(settings.log_level))
    return create_app(settings)


def _problem(status: int, detail: str) -> JSONResponse:
    return JSONResponse({"detail": detail}, status_code=status)


async def _validation_error(_: Request, exc: RequestValidationError) -> JSONResponse:
    parts = []
    for e in exc.errors():
        loc = ".".join(str(p) for p in e.get("loc", ()))
        parts.append(f"{loc}: {e.get('msg', 'invalid')}")
    return _problem(422, "; ".join(parts) or "invalid request")


async def _payload_error(_: Request, exc: PayloadError) -> JSONResponse:
    return _problem(exc.status, str(exc))


async def _store_unavailable(request: Request, exc: StoreUnavailable) -> JSONResponse:
    request.app.state.hynn.metrics.refused("store_unavailable")
    response = _problem(503, str(exc))
    response.headers["Retry-After"] = str(exc.retry_after_s)
    return response


async def _refused(request: Request, exc: Refused) -> JSONResponse:
    request.app.state.hynn.metrics.refused(exc.reason)
    response = _problem(exc.status, str(exc))
    response.headers["Retry-After"] = exc.retry_after
    return response


def _method_not_allowed(routes: list[APIRoute]) -> Any:
    """405 with every method of the path in ``Allow``: Starlette names only the first route's
    (``GET`` for ``/sessions/{session_id}``, which also serves ``DELETE``)."""
    allowed: dict[str, set[str]] = {}
    for route in routes:
        allowed.setdefault(route.path, set()).update(route.methods or ())

    async def handler(request: Request, exc: HTTPException) -> JSONResponse:
        path = getattr(request.scope.get("route"), "path", None)
        methods = allowed.get(path or "")
        headers = dict(exc.headers or {})
        if methods:
            headers["Allow"] = ", ".join(sorted(methods))
        return JSONResponse({"detail": exc.detail}, status_code=405, headers=headers)

    return handler


async def _client_gone(_: Request, exc: ClientDisconnect) -> JSONResponse:
    """The client left, or its body timed out (service.api.connections), before its request was
    read: nobody to answer, and nothing went wrong here (the status is for the metrics)."""
    return _problem(408, "the client went away before its request arrived")


async def _unexpected_error(_: Request, exc: Exception) -> JSONResponse:
    log.exception("unhandled error", exc_info=exc)
    return _problem(500, "internal error (logged)")


def _install_error_handlers(app: FastAPI) -> None:
    """Every error as ``{"detail": ...}`` (FastAPI's own handler already does HTTPException).

    Starlette picks a handler by the exception's class hierarchy, on every route alike."""
    api_routes = [r for r in router.routes + health_router.routes if isinstance(r, APIRoute)]
    handlers: dict[type[Exception] | int, Any] = {
        405: _method_not_allowed(api_routes),
        RequestValidationError: _validation_error,
        PayloadError: _payload_error,
        StoreUnavailable: _store_unavailable,
        Refused: _refused,
        ClientDisconnect: _client_gone,
        Exception: _unexpected_error,
    }
    for exc_type, handler in handlers.items():
        app.add_exception_handler(exc_type, handler)
