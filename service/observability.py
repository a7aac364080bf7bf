"""Prometheus metrics and the access log.

Each app has its own ``CollectorRegistry`` so several apps (tests) never collide. With several
uvicorn workers (``hynn serve --workers N``), prometheus_client's multiprocess mode keeps every
worker's counters and histograms in the replica's folder (:mod:`service.replica`) and a scrape of
any worker answers the replica's sums.
"""

from __future__ import annotations

import logging
import math
import time
from collections import deque
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any

from prometheus_client import (
    CollectorRegistry,
    Counter,
    Gauge,
    Histogram,
    disable_created_metrics,
)
from prometheus_client.metrics import MetricWrapperBase
from prometheus_client.metrics_core import GaugeMetricFamily, Metric
from prometheus_client.multiprocess import MultiProcessCollector
from starlette.requests import Request
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.replica import ReplicaFolder, replica_folder
from service.tracking.fixes import CHI2_95, MISFIT_SHARE

log = logging.getLogger("service.access")
_LATENCY_BUCKETS = (0.0005, 0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0, 2.0, 5.0)
_BATCH_BUCKETS = (1, 2, 4, 8, 16, 32, 64, 128, 256, 512, 1024)
#: The fixes' normalised innovation squared: about the chi-square(2) median (1.39), mean (2),
#: 95 % and 99 % quantiles (5.99, 9.21), and far beyond for a model that does not fit.
_NIS_BUCKETS = (0.1, 0.5, 1.0, 1.39, 2.0, 3.0, 4.6, 5.99, 9.21, 13.8, 25.0, 50.0, 100.0, 1000.0)
#: The latest accepted fixes of a model version that its calibration covers, per worker.
CALIBRATION_WINDOW = 1000
#: What a calibrated model's window shows when its fixes err independently from frame to frame:
#: the chi-square(2) mean, and 95 % inside. Fixes that err alike along a route show less: the
#: prediction follows their error (docs/decisions/016-model-health-nis.md).
EXPECTED_MEAN_NIS, EXPECTED_INSIDE_95 = 2.0, 1.0 - math.exp(-CHI2_95 / 2.0)
#: A window drifts when its mean NIS leaves this range or fewer than this share of its fixes
#: lie inside their 95 % ellipse (a session's misfit); with fewer fixes it tells nothing yet.
#: The range and the count are the HynnModelNisDrift alert's (docker/prometheus/rules); the
#: range spans what healthy bundles show (docs/decisions/016-model-health-nis.md).
NIS_DRIFT_RANGE = (0.5, 3.0)
DRIFT_MIN_INSIDE_95 = 1.0 - MISFIT_SHARE
DRIFT_MIN_FIXES = 50
#: A window's sums: (fixes, sum of their NIS, fixes within the 95 % quantile).
Sums = tuple[int, float, int]


class Metrics:
    """The service's metrics, by route and model.

    The calibration of a model version is a window per worker of its latest accepted fixes;
    a replica's is the pool of its workers' windows (their sums added): each worker sees a
    share of the replica's robots, and pooling weighs each window by its fixes, so the figures
    mean what one worker's do, over more fixes. A worker writes its windows into its snapshot
    in the replica's folder (:meth:`window_sums`, at most a second old) and reads the others'
    there, for ``/metrics`` and ``GET /models`` alike. The windows of a retired version go
    with it (:meth:`model_versions`), which a gauge in prometheus_client's multiprocess mode
    could not do (its files keep every series they ever held): the calibration and the loaded
    versions are collected on each scrape instead.
    """

    def __init__(self) -> None:
        disable_created_metrics()  # the *_created series only double the scrape
        self.registry = CollectorRegistry()
        folder = replica_folder()
        self.replica = ReplicaFolder(folder) if folder is not None else None
        #: What ``/metrics`` exposes: the registry, or in a replica of several workers every
        #: worker's counters from the replica's folder.
        self.exposition = self.registry if folder is None else _replica_exposition(folder)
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
        self.sessions = Gauge(  # the store's count, the same in every worker: the latest read
            "hynn_sessions_live",
            "Live robot sessions.",
            registry=r,
            multiprocess_mode="livemostrecent",
        )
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
            "the fix's stated covariance plus the prediction's (re-localisations left out): "
            "about 1-2 on average while the model's stated errors hold.",
            ["model"],
            buckets=_NIS_BUCKETS,
            registry=r,
        )
        self._windows: dict[tuple[str, str], _NisWindow] = {}
        self._versions: list[tuple[str, str, bool]] = []
        self._children: dict[tuple[MetricWrapperBase, tuple[str, ...]], Any] = {}
        self.exposition.register(_Collected(self._collect))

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

    def observe_fixes(self, model_id: str, version: str, nis: Sequence[float]) -> None:
        """The NIS of fixes the tuned filter accepted: the histogram and the version's windowed
        calibration, a model's health as the filter sees it (docs/deployment.md)."""
        if not nis:
            return
        histogram = self.child(self.fix_nis, model_id)
        window = self._windows.get((model_id, version))
        if window is None:
            window = self._windows[(model_id, version)] = _NisWindow(CALIBRATION_WINDOW)
        for v in nis:
            histogram.observe(v)
            window.add(v)

    def model_versions(self, loaded: Sequence[tuple[str, str, bool]]) -> None:
        """The (model id, version, current) of every loaded version (``hynn_model_version``);
        the windows of the retired ones go."""
        self._versions = list(loaded)
        keep = {(model_id, version) for model_id, version, _ in loaded}
        self._windows = {k: w for k, w in self._windows.items() if k in keep}

    def window_sums(self) -> list[tuple[str, str, int, float, int]]:
        """This worker's windows as (model id, version, *:data:`Sums`), for its snapshot."""
        return [(m, v, len(w.values), w.total, w.inside) for (m, v), w in self._windows.items()]

    def pooled(self) -> dict[tuple[str, str], Sums]:
        """The windows of this worker and, in a replica, of its other live workers, added."""
        rows: Iterable[Sequence[Any]] = self.window_sums()
        if self.replica is not None:
            peers = self.replica.snapshots()
            peers.pop(self.replica.pid, None)
            rows = [*rows, *(row for s in peers.values() for row in s.get("windows", []))]
        out: dict[tuple[str, str], Sums] = {}
        for model_id, version, n, total, inside in rows:
            before = out.get((model_id, version), (0, 0.0, 0))
            out[(model_id, version)] = (before[0] + n, before[1] + total, before[2] + inside)
        return out

    def calibration_of(
        self, model_id: str, version: str, pooled: dict[tuple[str, str], Sums] | None = None
    ) -> dict[str, object] | None:
        """The version's windowed calibration (``/models``), None before any accepted fix;
        ``pooled`` is :meth:`pooled`, read once for several versions."""
        n, total, inside = (self.pooled() if pooled is None else pooled).get(
            (model_id, version), (0, 0.0, 0)
        )
        if not n:
            return None
        mean, share = total / n, inside / n
        return {
            "fixes": n,
            "mean_nis": mean,
            "inside_95": share,
            "verdict": verdict(n, mean, share),
        }

    def _collect(self) -> list[Metric]:
        calibration = GaugeMetricFamily(
            "hynn_model_calibration",
            f"Over the latest {CALIBRATION_WINDOW} fixes of a model version the tuned filter "
            "accepted in each worker, pooled over the replica's workers: fixes, mean_nis (about "
            "2 while its stated errors hold) and inside_95 (the share of NIS within the 95 % "
            "quantile: 0.95 then).",
            labels=["model", "version", "figure"],
        )
        for (model_id, version), (n, total, inside) in sorted(self.pooled().items()):
            if n:
                for figure, value in (("fixes", n), ("mean_nis", total / n)):
                    calibration.add_metric([model_id, version, figure], value)
                calibration.add_metric([model_id, version, "inside_95"], inside / n)
        versions = GaugeMetricFamily(
            "hynn_model_version",
            "The loaded versions of each model (in the worker answering the scrape; a "
            "replica's workers follow one reload): 1 for the version the model id names, 0 "
            "for the older ones still serving the sessions pinned to them.",
            labels=["model", "version"],
        )
        for model_id, version, current in self._versions:
            versions.add_metric([model_id, version], 1 if current else 0)
        return [calibration, versions]


def _replica_exposition(folder: Path) -> CollectorRegistry:
    registry = CollectorRegistry()
    MultiProcessCollector(registry, str(folder))
    return registry


class _Collected:
    """A collector whose families are made on each scrape."""

    def __init__(self, collect: Callable[[], list[Metric]]) -> None:
        self.collect = collect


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
