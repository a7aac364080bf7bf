"""A small synchronous client of the localisation service, as a robot would use it.

It speaks the service's public protocol only (never imports ``service``): sessions with Kalman
options, and ``/locate`` with either a JSON body (modulus + argument arrays) or the compact
binary body (little-endian float32 features, metadata in the query), which costs far less to
encode and parse; or, with ``protocol="ws"``, each session's frames over one WebSocket
(``/stream``, :mod:`simulator_client.stream`), the rest over HTTP. What travels either way
is in :mod:`simulator_client.messages`.

It rides out a short outage (a replica restarting, the session store coming back): a 503 is
retried after its ``Retry-After``, and a lost connection is retried for requests that are safe
to repeat (reads, deletes and ``/locate``, which the service answers once per session and
timestamp), until ``retry_s`` has passed. A lost WebSocket is not re-opened.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any, Literal

import httpx
import numpy as np
import orjson

from csi.geometry import N_SUBCARRIERS
from simulator_client.grid_options import KALMAN_CHOICES
from simulator_client.local_server import poll_ready
from simulator_client.messages import (
    Estimate,
    ServiceError,
    Twist,
    error_detail,
    frame_features,
)
from simulator_client.stream import FrameStream
from wire import API_KEY_HEADER, JSON, OCTET

Encoding = Literal["binary", "json"]
#: How frames travel: one HTTP request each, or one WebSocket per session (``/stream``).
Protocol = Literal["http", "ws"]
PROTOCOLS: tuple[str, ...] = ("http", "ws")
#: Longest wait between two tries, s (a server's Retry-After is capped to it).
MAX_RETRY_WAIT_S = 2.0


@dataclass(frozen=True)
class KalmanSpec:
    """The Kalman options of a session; ``None`` leaves a field at the server's default."""

    enabled: bool
    mode: str = "tuned"
    process_noise: float | None = None
    gate_chi2: float | None = None
    reinit_after: int | None = None
    initial_speed_std: float | None = None

    @classmethod
    def named(cls, name: str) -> KalmanSpec:
        """``off`` (raw estimates only), or a filter mode: ``tuned``, ``paper`` (the paper's
        filter) or ``mcl`` (Monte Carlo localisation)."""
        if name not in KALMAN_CHOICES:
            raise ValueError(f"unknown Kalman choice {name!r}; expected one of {KALMAN_CHOICES}")
        return cls(enabled=False) if name == "off" else cls(enabled=True, mode=name)

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {"enabled": self.enabled, "mode": self.mode}
        for key in ("process_noise", "gate_chi2", "reinit_after", "initial_speed_std"):
            if getattr(self, key) is not None:
                out[key] = getattr(self, key)
        return out


class LocateClient:
    """``with LocateClient(url) as c: sid = c.create_session(64, kalman); c.locate(f, t, sid)``."""

    def __init__(
        self,
        base_url: str,
        *,
        api_key: str | None = None,
        timeout_s: float = 30.0,
        encoding: Encoding = "binary",
        retry_s: float = 10.0,
        transport: httpx.BaseTransport | None = None,
        protocol: Protocol = "http",
    ) -> None:
        if encoding not in ("binary", "json"):
            raise ValueError(f"encoding must be 'binary' or 'json', got {encoding!r}")
        if protocol not in PROTOCOLS:
            raise ValueError(f"protocol must be one of {PROTOCOLS}, got {protocol!r}")
        if retry_s < 0:
            raise ValueError(f"retry_s must be >= 0, got {retry_s}")
        headers = {API_KEY_HEADER: api_key} if api_key else {}
        self.encoding = encoding
        self.protocol = protocol
        self.retry_s = retry_s
        self.api_key = api_key
        self.timeout_s = timeout_s
        self._streams: dict[str, FrameStream] = {}  # protocol "ws": each session's WebSocket
        #: How many tries were repeated (503s and lost connections), for reports and tests.
        self.retries = 0
        self._http = httpx.Client(
            base_url=base_url.rstrip("/"), timeout=timeout_s, headers=headers, transport=transport
        )

    def __enter__(self) -> LocateClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        for stream in self._streams.values():
            stream.close()
        self._streams.clear()
        self._http.close()

    # --- plumbing -------------------------------------------------------------------------

    def _request(
        self, method: str, route: str, *, repeatable: bool | None = None, **kwargs: Any
    ) -> httpx.Response:
        """One request, retried through a short outage (see the module's docstring)."""
        if repeatable is None:
            repeatable = method in ("GET", "DELETE")
        deadline = time.monotonic() + self.retry_s
        while True:
            wait = MAX_RETRY_WAIT_S / 4
            try:
                response = self._http.request(method, route, **kwargs)
            except httpx.TransportError as exc:
                if not repeatable or time.monotonic() + wait > deadline:
                    raise ServiceError(
                        0, f"cannot reach {self._http.base_url}: {exc}", route
                    ) from None
            else:
                if response.status_code != 503:
                    break
                wait = _retry_after(response)
                if time.monotonic() + wait > deadline:
                    break
            self.retries += 1
            time.sleep(wait)
        if response.status_code >= 400:
            raise ServiceError(response.status_code, error_detail(response.content), route)
        return response

    # --- service --------------------------------------------------------------------------

    def wait_ready(self, timeout_s: float = 60.0, poll_s: float = 0.2) -> None:
        """Block until ``/readyz`` answers 200 (models loaded and warmed up)."""

        def probe() -> str | None:
            try:
                response = self._http.get("/readyz")
            except httpx.HTTPError as exc:
                return str(exc)
            if response.status_code == 200:
                return None
            return f"HTTP {response.status_code}: {response.text[:200]}"

        last = poll_ready(probe, timeout_s, poll_s)
        if last is not None:
            raise ServiceError(503, f"not ready after {timeout_s:.0f} s ({last})", "/readyz")

    def models(self) -> list[dict[str, Any]]:
        data: list[dict[str, Any]] = self._request("GET", "/models").json()
        return data

    def create_session(
        self,
        n_antennas: int,
        kalman: KalmanSpec,
        *,
        array: str = "ULA",
        model: str | None = None,
        initial_pose: tuple[float, float] | None = None,
        initial_yaw: float | None = None,
        area: list[tuple[float, float]] | None = None,
    ) -> str:
        """A new robot session; returns its server-made id. ``area``: the polygon (m) the
        robot moves in; ``initial_yaw``: its heading at ``initial_pose`` (rad)."""
        body: dict[str, Any] = {"kalman": kalman.to_json()}
        if model is not None:
            body["model"] = model
        else:
            body.update(array=array, n_antennas=n_antennas)
        if initial_pose is not None:
            body["initial_pose"] = {"x": initial_pose[0], "y": initial_pose[1]}
            if initial_yaw is not None:
                body["initial_pose"]["yaw"] = initial_yaw
        if area is not None:
            body["area"] = {"polygon": [list(p) for p in area]}
        session_id: str = self._request("POST", "/sessions", json=body).json()["session_id"]
        return session_id

    def session(self, session_id: str) -> dict[str, Any]:
        data: dict[str, Any] = self._request("GET", f"/sessions/{session_id}").json()
        return data

    def delete_session(self, session_id: str) -> None:
        stream = self._streams.pop(session_id, None)
        if stream is not None:
            stream.close()
        self._request("DELETE", f"/sessions/{session_id}")

    def stream(
        self, session_id: str | None = None, *, model: str | None = None, layout: str = "polar"
    ) -> FrameStream:
        """A WebSocket for one session's frames (or stateless ones of ``model``)."""
        query = {"layout": layout}
        if session_id is not None:
            query["session_id"] = session_id
        if model is not None:
            query["model"] = model
        return FrameStream(str(self._http.base_url), query, self.api_key, self.timeout_s)

    def odometry(self, session_id: str, timestamp: float, twist: Twist) -> dict[str, Any]:
        """An odometry-only update of a session (between CSI frames); its filtered state."""
        body = {"timestamp": float(timestamp), **twist.to_json()}
        data: dict[str, Any] = orjson.loads(
            self._request("POST", f"/sessions/{session_id}/odometry", json=body).content
        )
        return data

    def locate(
        self,
        polar_features: np.ndarray,
        timestamp: float,
        session_id: str | None = None,
        odometry: Twist | None = None,
    ) -> Estimate:
        """Post one frame (polar features ``A1S1Mod, A1S1Arg, ...``, with the robot's latest
        odometry when given) and parse the answer. With protocol ``ws`` a session's frames go
        over its own WebSocket, opened at its first frame."""
        f = frame_features(polar_features)
        start = time.perf_counter()
        if self.protocol == "ws" and session_id is not None:
            stream = self._streams.get(session_id)
            if stream is None:
                stream = self._streams[session_id] = self.stream(session_id)
            stream.send(f, timestamp, odometry)
            data = stream.receive()
            return Estimate.of(data, (time.perf_counter() - start) * 1000.0)
        if self.encoding == "binary":
            params: dict[str, Any] = {"timestamp": repr(float(timestamp)), "layout": "polar"}
            if session_id is not None:
                params["session_id"] = session_id
            if odometry is not None:
                params.update(odometry.to_query())
            response = self._request(
                "POST",
                "/locate",
                repeatable=True,
                content=f.tobytes(),
                params=params,
                headers={"Content-Type": OCTET},
            )
        else:
            pairs = f.reshape(-1, N_SUBCARRIERS, 2)
            body: dict[str, Any] = {
                "timestamp": float(timestamp),
                "csi": {
                    "modulus": np.ascontiguousarray(pairs[..., 0]),
                    "argument": np.ascontiguousarray(pairs[..., 1]),
                },
            }
            if session_id is not None:
                body["session_id"] = session_id
            if odometry is not None:
                body["odometry"] = odometry.to_json()
            response = self._request(
                "POST",
                "/locate",
                repeatable=True,
                content=orjson.dumps(body, option=orjson.OPT_SERIALIZE_NUMPY),
                headers={"Content-Type": JSON},
            )
        round_trip_ms = (time.perf_counter() - start) * 1000.0
        return Estimate.of(orjson.loads(response.content), round_trip_ms)


def _retry_after(response: httpx.Response) -> float:
    """The server's Retry-After in seconds (capped), or a short default."""
    try:
        return min(max(float(response.headers.get("Retry-After", "")), 0.05), MAX_RETRY_WAIT_S)
    except ValueError:
        return MAX_RETRY_WAIT_S / 4
