"""The FastAPI application: ``create_app(settings)`` builds it, its lifespan loads the bundles.

Loading and warming the models happens in the background after start-up, so ``/healthz`` answers
at once and ``/readyz`` turns 200 only when every bundle is loaded and warmed up. Everything a
route needs comes through dependencies (:func:`get_state`, :func:`get_caller`), never globals.
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import AsyncIterator, Awaitable, Callable
from contextlib import asynccontextmanager
from typing import Any

from fastapi import FastAPI, HTTPException, Request, Response
from fastapi.exception_handlers import http_exception_handler
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from fastapi.routing import APIRoute
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from csi.bundle import BundleError
from service.deps import API_KEY_HEADER, AppState, get_caller
from service.inference import MicroBatcher, Model, discover_bundles
from service.observability import Metrics
from service.openapi import openapi_schema
from service.payloads import PayloadError
from service.routes import router
from service.sessions import SessionStore, open_store
from service.settings import Settings

log = logging.getLogger("service.app")


class BodyTooLarge(HTTPException):
    """An HTTPException, so FastAPI's own body parsing passes it through as a 413."""

    def __init__(self, limit: int) -> None:
        super().__init__(413, f"request body over {limit} bytes")


class BodyLimitMiddleware:
    """Refuse bodies over ``limit`` bytes, whether announced by Content-Length or streamed."""

    def __init__(self, app: ASGIApp, limit: int) -> None:
        self.app = app
        self.limit = limit

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        for name, value in scope["headers"]:
            if name == b"content-length" and value.isdigit() and int(value) > self.limit:
                await _send_problem(send, 413, f"request body over {self.limit} bytes")
                return
        seen = 0

        async def limited() -> Message:
            nonlocal seen
            message = await receive()
            seen += len(message.get("body", b""))
            if seen > self.limit:
                raise BodyTooLarge(self.limit)
            return message

        await self.app(scope, limited, send)


async def _send_problem(send: Send, status: int, detail: str) -> None:
    body = JSONResponse({"detail": detail}, status).body
    headers = [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())]
    await send({"type": "http.response.start", "status": status, "headers": headers})
    await send({"type": "http.response.body", "body": body})


class MetricsMiddleware:
    """Count and time every request by route template, method, status and model."""

    def __init__(self, app: ASGIApp, metrics: Metrics, access_log: bool = False) -> None:
        self.app = app
        self.metrics = metrics
        self.access_log = access_log

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        start = time.perf_counter()
        status = 500

        async def send_status(message: Message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = message["status"]
            await send(message)

        try:
            await self.app(scope, receive, send_status)
        finally:
            route = getattr(scope.get("route"), "path", "unmatched")
            model = str(scope.get("state", {}).get("model_id", ""))
            seconds = time.perf_counter() - start
            self.metrics.requests.labels(route, scope["method"], str(status), model).inc()
            self.metrics.latency.labels(route, model).observe(seconds)
            if self.access_log:
                log.info(
                    "request",
                    extra={
                        "method": scope["method"],
                        "path": scope["path"],
                        "route": route,
                        "status": status,
                        "model": model,
                        "ms": round(seconds * 1000.0, 3),
                    },
                )


class LocateFastPath:
    """``POST /locate`` and ``/locate/batch`` straight to their route functions.

    Under load the Python work of a request caps frames/s (one GIL), and FastAPI 0.168's router
    (a linear scan of every route, twice) and dependency solver were about a third of it:
    80 us for an empty ``/healthz`` in process. The functions in :mod:`service.routes` stay the
    one implementation and the OpenAPI schema: this calls them with the same dependencies
    (:func:`get_caller`) and turns errors into the same responses (:data:`ERROR_HANDLERS`).
    Every other request, and any other method on these paths, goes through FastAPI.
    """

    def __init__(self, app: ASGIApp, state: AppState) -> None:
        self.app = app
        self.state = state
        self.routes = {
            route.path: route
            for route in router.routes
            if isinstance(route, APIRoute)
            and route.path in ("/locate", "/locate/batch")
            and "POST" in (route.methods or ())
        }

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        route = self.routes.get(scope["path"]) if scope["type"] == "http" else None
        if route is None or scope["method"] != "POST":
            await self.app(scope, receive, send)
            return
        scope["route"] = route  # the metrics label, as FastAPI would set it
        request = Request(scope, receive)
        try:
            caller = await get_caller(self.state, request.headers.get(API_KEY_HEADER))
            response: Response = await route.endpoint(request, self.state, caller)
        except Exception as exc:
            handler = next(h for t, h in ERROR_HANDLERS.items() if isinstance(exc, t))
            response = await handler(request, exc)
        await response(scope, receive, send)


async def _load_models(state: AppState) -> None:
    """Load, warm up and start a batcher for every bundle (in a thread: ORT loading blocks)."""
    s = state.settings
    try:
        paths = discover_bundles(s.models)
        if not paths:
            raise BundleError(f"no model bundles under {s.models}")
        for path in paths:
            model = await asyncio.to_thread(Model.load, path, s.variant, s.intra_op_threads)
            if model.model_id in state.models:
                raise BundleError(f"two bundles have the model id {model.model_id!r}")
            await asyncio.get_running_loop().run_in_executor(model.executor, model.warm_up)
            batcher = MicroBatcher(
                model,
                max_batch=s.max_batch,
                max_wait_s=s.max_wait_ms / 1000.0,
                enabled=s.batching,
                observer=state.metrics.observe_inference,
                in_flight=lambda: state.in_flight,
            )
            batcher.start()
            state.models[model.model_id] = model
            state.batchers[model.model_id] = batcher
            log.info(
                "model loaded",
                extra={"model": model.model_id, "variant": model.variant, "path": str(path)},
            )
        state.ready = True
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
        try:
            yield
        finally:
            loader.cancel()
            for batcher in state.batchers.values():
                await batcher.stop()
            for model in state.models.values():
                model.executor.shutdown(wait=False)
            await state.store.close()

    app = FastAPI(
        title="HyNN-Locate",
        version="0.1.0",
        summary="Indoor robot localisation from Massive-MIMO CSI, with per-robot Kalman filtering.",
        lifespan=lifespan,
        # /metrics is the service's telemetry; FastAPI's OpenTelemetry hook looked up the global
        # providers (reading os.environ) on every request: 7 % of the GIL at 1,900 frames/s.
        telemetry={"tracing": False, "metrics": False, "logs": False},
    )
    state = AppState(
        settings=settings,
        store=store
        or open_store(settings.session_store, settings.max_sessions, settings.session_idle_s),
    )
    app.state.hynn = state
    app.openapi = lambda: openapi_schema(app)  # type: ignore[method-assign]
    app.include_router(router)
    app.add_middleware(LocateFastPath, state=state)
    app.add_middleware(BodyLimitMiddleware, limit=settings.max_body_bytes)
    app.add_middleware(MetricsMiddleware, metrics=state.metrics, access_log=settings.access_log)
    _install_error_handlers(app)
    return app


def create_app_from_env() -> FastAPI:
    """Factory for ``uvicorn --factory`` workers: settings from ``HYNN_*`` variables."""
    import logging.config

    from service.observability import log_config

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


async def _unexpected_error(_: Request, exc: Exception) -> JSONResponse:
    log.exception("unhandled error", exc_info=exc)
    return _problem(500, "internal error (logged)")


Handler = Callable[[Request, Any], Awaitable[Response]]

#: How every error becomes a response, for FastAPI's routes and for the :class:`LocateFastPath`.
ERROR_HANDLERS: dict[type[Exception], Handler] = {
    HTTPException: http_exception_handler,
    RequestValidationError: _validation_error,
    PayloadError: _payload_error,
    Exception: _unexpected_error,
}


def _install_error_handlers(app: FastAPI) -> None:
    for exc_type, handler in ERROR_HANDLERS.items():
        if exc_type is not HTTPException:  # FastAPI's own handler already
            app.add_exception_handler(exc_type, handler)
