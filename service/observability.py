"""Prometheus metrics and structured (JSON-lines) logs.

Each app has its own ``CollectorRegistry`` so several apps (tests) never collide; with several
uvicorn workers each worker exposes its own counters (scrape them per worker or aggregate).
"""

from __future__ import annotations

import logging
import math
import time
from collections import deque
from collections.abc import Sequence
from typing import Any

import orjson
from prometheus_client import (
    CollectorRegistry,
    Counter,
    Gauge,
    Histogram,
    disable_created_metrics,
)
from prometheus_client.metrics import MetricWrapperBase
from starlette.requests import Request
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.tracking.fixes import CHI2_95, MISFIT_SHARE

log = logging.getLogger("service.access")
_LATENCY_BUCKETS = (0.0005, 0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0, 2.0, 5.0)
_BATCH_BUCKETS = (1, 2, 4, 8, 16, 32, 64, 128, 256, 512, 1024)
#: The fixes' normalised innovation squared: about the chi-square(2) median (1.39), mean (2),
#: 95 % and 99 % quantiles (5.99, 9.21), and far beyond for a model that does not fit.
_NIS_BUCKETS = (0.1, 0.5, 1.0, 1.39, 2.0, 3.0, 4.6, 5.99, 9.21, 13.8, 25.0, 50.0, 100.0, 1000.0)
#: The latest accepted fixes of a model that its calibration gauges cover (per worker).
CALIBRATION_WINDOW = 1000
#: What a calibrated model's window shows: the chi-square(2) mean, and 95 % inside.
EXPECTED_MEAN_NIS, EXPECTED_INSIDE_95 = 2.0, 1.0 - math.exp(-CHI2_95 / 2.0)
#: A window drifts when its mean NIS leaves this range or fewer than this share of its fixes
#: lie inside their 95 % ellipse (a session's misfit); with fewer fixes it tells nothing yet.
#: The range and the count are the HynnModelNisDrift alert's (docker/prometheus/rules).
NIS_DRIFT_RANGE = (1.0, 4.0)
DRIFT_MIN_INSIDE_95 = 1.0 - MISFIT_SHARE
DRIFT_MIN_FIXES = 50


class Metrics:
    """The service's metrics, by route and model."""

    def __init__(self) -> None:
        disable_created_metrics()  # the *_created series only double the scrape
        self.registry = CollectorRegistry()
        r = self.registry
        self.requests = Counter(
            "hynn_http_requests",
            "HTTP requests by route, method, status and model.",
            ["route", "method", "status", "model"],
            registry=r,
        )
        self.latency = Histogram(
            "hynn_http_request_duration_seconds",
            "Server-side request latency by route and model.",
            ["route", "model"],
            buckets=_LATENCY_BUCKETS,
            registry=r,
        )
        self.batch_size = Histogram(
            "hynn_inference_batch_size",
            "Frames per ONNX Runtime run.",
            ["model"],
            buckets=_BATCH_BUCKETS,
            registry=r,
        )
        self.inference = Histogram(
            "hynn_inference_duration_seconds",
            "Time of one ONNX Runtime run (a whole micro-batch).",
            ["model"],
            buckets=_LATENCY_BUCKETS,
            registry=r,
        )
        self.frames = Counter("hynn_frames", "Frames located.", ["model"], registry=r)
        self.rejected = Counter(
            "hynn_measurements_rejected",
            "Measurements rejected by the Kalman gate.",
            ["model"],
            registry=r,
        )
        self.misfits = Counter(
            "hynn_misfit_frames",
            "Session frames answered with misfit true: by how far they err from the track, "
            "most of the session's fixes fall outside their stated 95 % ellipses (the bundle "
            "does not fit these frames).",
            ["model"],
            registry=r,
        )
        self.sessions = Gauge("hynn_sessions_live", "Live robot sessions.", registry=r)
        self.refusals = Counter(
            "hynn_refusals",
            "Requests, frames and connections refused by a limit or an unavailable dependency, "
            "by reason (frame_rate, in_flight, session_rate, session_quota, sessions, "
            "feeds_per_key, feeds, stream_rate, streams_per_key, streams, overloaded, "
            "store_unavailable).",
            ["reason"],
            registry=r,
        )
        self.fix_nis = Histogram(
            "hynn_fix_nis",
            "Normalised innovation squared of the fixes the tuned filter accepted, against "
            "the fix's stated covariance plus the prediction's: about 2 on average while the "
            "model's stated errors hold.",
            ["model"],
            buckets=_NIS_BUCKETS,
            registry=r,
        )
        self.calibration = Gauge(
            "hynn_model_calibration",
            f"Over the latest {CALIBRATION_WINDOW} fixes of a model the tuned filter accepted: "
            "mean_nis (about 2 while its stated errors hold) and inside_95 (the share of NIS "
            "within the 95 % quantile: 0.95 then).",
            ["model", "figure"],
            registry=r,
        )
        self.versions = _versions_gauge(r)
        self._windows: dict[str, _NisWindow] = {}
        self._children: dict[tuple[MetricWrapperBase, tuple[str, ...]], Any] = {}

    def child(self, metric: MetricWrapperBase, *labels: str) -> Any:
        """``metric.labels(*labels)``, remembered: prometheus_client's own lookup takes a lock
        and checks the labels on every call, a few microseconds on every request's path."""
        key = (metric, labels)
        found = self._children.get(key)
        if found is None:
            found = self._children[key] = metric.labels(*labels)
        return found

    def refused(self, reason: str, n: int = 1) -> None:
        """Count ``n`` refusals for ``reason``."""
        self.child(self.refusals, reason).inc(n)

    def observe_inference(self, model_id: str, batch: int, seconds: float) -> None:
        self.child(self.batch_size, model_id).observe(batch)
        self.child(self.inference, model_id).observe(seconds)

    def observe_fixes(self, model_id: str, nis: Sequence[float]) -> None:
        """The NIS of fixes the tuned filter accepted: the histogram and the model's windowed
        calibration, a model's health as the filter sees it (docs/deployment.md)."""
        if not nis:
            return
        histogram = self.child(self.fix_nis, model_id)
        window = self._windows.get(model_id)
        if window is None:
            window = self._windows[model_id] = _NisWindow(CALIBRATION_WINDOW)
        for v in nis:
            histogram.observe(v)
            window.add(v)
        self.child(self.calibration, model_id, "mean_nis").set(window.total / len(window.values))
        inside = window.inside / len(window.values)
        self.child(self.calibration, model_id, "inside_95").set(inside)

    def model_versions(self, loaded: Sequence[tuple[str, str, bool]]) -> None:
        """Set ``hynn_model_version`` to the (model id, version, current) of every loaded
        version, dropping the retired ones."""
        self.versions.clear()
        for model_id, version, current in loaded:
            self.versions.labels(model_id, version).set(1 if current else 0)

    def calibration_of(self, model_id: str) -> dict[str, object] | None:
        """The model's windowed calibration (``/models``), None before any accepted fix."""
        window = self._windows.get(model_id)
        if window is None or not window.values:
            return None
        n = len(window.values)
        mean, inside = window.total / n, window.inside / n
        return {
            "fixes": n,
            "mean_nis": mean,
            "inside_95": inside,
            "verdict": verdict(n, mean, inside),
        }


def verdict(fixes: int, mean_nis: float, inside_95: float) -> str:
    """``fits``, ``drifting`` or ``too_few_fixes``: a window against the drift limits."""
    if fixes < DRIFT_MIN_FIXES:
        return "too_few_fixes"
    low, high = NIS_DRIFT_RANGE
    drifting = not low <= mean_nis <= high or inside_95 < DRIFT_MIN_INSIDE_95
    return "drifting" if drifting else "fits"


def drift_limits() -> dict[str, object]:
    """The figures a window is judged by (``/models``: the live map and ``hynn models
    health`` show them, never their own copies)."""
    return {
        "expected_mean_nis": EXPECTED_MEAN_NIS,
        "expected_inside_95": EXPECTED_INSIDE_95,
        "mean_nis_range": list(NIS_DRIFT_RANGE),
        "min_inside_95": DRIFT_MIN_INSIDE_95,
        "min_fixes": DRIFT_MIN_FIXES,
    }


def _versions_gauge(registry: CollectorRegistry) -> Gauge:
    return Gauge(
        "hynn_model_version",
        "The loaded versions of each model: 1 for the version the model id names, 0 for the "
        "older ones still serving the sessions pinned to them.",
        ["model", "version"],
        registry=registry,
    )


class _NisWindow:
    """The latest NIS values with their running sum and count within the 95 % quantile."""

    __slots__ = ("inside", "total", "values")

    def __init__(self, size: int) -> None:
        self.values: deque[float] = deque(maxlen=size)
        self.total = 0.0
        self.inside = 0

    def add(self, v: float) -> None:
        if len(self.values) == self.values.maxlen:
            old = self.values[0]
            self.total -= old
            self.inside -= old <= CHI2_95
        self.values.append(v)
        self.total += v
        self.inside += v <= CHI2_95


_MODEL_KEY = "hynn_model_id"


def label_model(request: Request, model_id: str) -> None:
    """Name the model that serves this request, for the metrics (``request.state``)."""
    setattr(request.state, _MODEL_KEY, model_id)


class MetricsMiddleware:
    """Count and time every request by route template, method, status and model.

    The route template is ``scope["route"]``, which the matching route sets (FastAPI's
    ``APIRoute``, and :class:`~service.api.direct_route.DirectRoute`); the model is what the
    endpoint named with :func:`label_model`. Either is read once the response is sent.
    """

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
            model = str(scope.get("state", {}).get(_MODEL_KEY, ""))
            seconds = time.perf_counter() - start
            metrics = self.metrics
            metrics.child(metrics.requests, route, scope["method"], str(status), model).inc()
            metrics.child(metrics.latency, route, model).observe(seconds)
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


_RESERVED = set(vars(logging.makeLogRecord({}))) | {"message", "asctime", "color_message"}


class JsonFormatter(logging.Formatter):
    """One JSON object a line: time, level, logger, process id (which worker), message and any
    ``extra=`` fields."""

    def format(self, record: logging.LogRecord) -> str:
        out: dict[str, Any] = {
            "ts": time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(record.created))
            + f".{int(record.msecs):03d}Z",
            "level": record.levelname.lower(),
            "logger": record.name,
            "pid": record.process,
            "msg": record.getMessage(),
        }
        out.update({k: v for k, v in vars(record).items() if k not in _RESERVED})
        if record.exc_info:
            out["exc"] = self.formatException(record.exc_info)
        return orjson.dumps(out, default=str).decode()


def log_config(level: str) -> dict[str, Any]:
    """A ``logging.config.dictConfig`` for our loggers and uvicorn's, all as JSON lines."""
    handler = {"class": "logging.StreamHandler", "formatter": "json", "stream": "ext://sys.stderr"}
    lvl = level.upper()
    return {
        "version": 1,
        "disable_existing_loggers": False,
        "formatters": {"json": {"()": JsonFormatter}},
        "handlers": {"default": handler},
        "loggers": {
            "service": {"handlers": ["default"], "level": lvl, "propagate": False},
            "uvicorn": {"handlers": ["default"], "level": lvl, "propagate": False},
            "uvicorn.access": {"handlers": [], "level": "WARNING", "propagate": False},
        },
    }
