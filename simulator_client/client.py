"""A small synchronous client of the localisation service, as a robot would use it.

It speaks the service's public protocol only (never imports ``service``): sessions with Kalman
options, and ``/locate`` with either a JSON body (modulus + argument arrays) or the compact
binary body (little-endian float32 features, metadata in the query), which costs far less to
encode and parse; or, with ``protocol="ws"``, each session's frames over one WebSocket
(``/stream``, :class:`FrameStream`), the rest over HTTP.
Positions are metres in the dataset frame, timestamps seconds, as the API defines them.

It rides out a short outage (a replica restarting, the session store coming back): a 503 is
retried after its ``Retry-After``, and a lost connection is retried for requests that are safe
to repeat (reads, deletes and ``/locate``, which the service answers once per session and
timestamp), until ``retry_s`` has passed. A lost WebSocket is not re-opened: its frames' fate
is unknown, so the error goes to the caller.
"""

from __future__ import annotations

import struct
import time
from contextlib import ExitStack
from dataclasses import dataclass
from typing import Any, Literal
from urllib.parse import urlencode

import httpx
import numpy as np
import orjson

from csi.geometry import N_SUBCARRIERS

Encoding = Literal["binary", "json"]
#: How frames travel: one HTTP request each, or one WebSocket per session (``/stream``).
Protocol = Literal["http", "ws"]
PROTOCOLS: tuple[str, ...] = ("http", "ws")
KALMAN_CHOICES: tuple[str, ...] = ("off", "paper", "tuned")
#: Longest wait between two tries, s (a server's Retry-After is capped to it).
MAX_RETRY_WAIT_S = 2.0


class ServiceError(RuntimeError):
    """The service answered with an error; ``detail`` is its message."""

    def __init__(self, status: int, detail: str, route: str) -> None:
        super().__init__(f"{route}: HTTP {status}: {detail}")
        self.status = status
        self.detail = detail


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
        """``off`` (raw estimates only), ``paper`` (the paper's filter) or ``tuned``."""
        if name not in KALMAN_CHOICES:
            raise ValueError(f"unknown Kalman choice {name!r}; expected one of {KALMAN_CHOICES}")
        return cls(enabled=False) if name == "off" else cls(enabled=True, mode=name)

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {"enabled": self.enabled, "mode": self.mode}
        for key in ("process_noise", "gate_chi2", "reinit_after", "initial_speed_std"):
            if getattr(self, key) is not None:
                out[key] = getattr(self, key)
        return out


@dataclass(frozen=True)
class Twist:
    """Wheel odometry as nav_msgs/Odometry's twist carries it (the API's ``odometry``)."""

    v: float  # m/s, twist.linear.x
    omega: float  # rad/s, twist.angular.z
    v_var: float  # (m/s)^2, twist.covariance[0]
    omega_var: float  # (rad/s)^2, twist.covariance[35]

    def to_json(self) -> dict[str, float]:
        return {"v": self.v, "omega": self.omega, "v_var": self.v_var, "omega_var": self.omega_var}

    def to_query(self) -> dict[str, str]:
        return {f"odom_{k}": repr(float(v)) for k, v in self.to_json().items()}


#: The header of a ``/stream`` message (service/README.md): little-endian magic ``HYNS``,
#: version 1, flags (1: odometry), reserved, timestamp (float64, s), v, omega, v_var, omega_var
#: (float32). The frame's float32 features follow, as in a binary ``/locate`` body.
STREAM_HEADER = struct.Struct("<4sBBHd4f")


def stream_message(features: bytes, timestamp: float, odometry: Twist | None = None) -> bytes:
    """One binary ``/stream`` message: header + little-endian float32 features."""
    if odometry is None:
        head = STREAM_HEADER.pack(b"HYNS", 1, 0, 0, timestamp, 0.0, 0.0, 0.0, 0.0)
    else:
        twist = (odometry.v, odometry.omega, odometry.v_var, odometry.omega_var)
        head = STREAM_HEADER.pack(b"HYNS", 1, 1, 0, timestamp, *twist)
    return head + features


def _features(polar_features: np.ndarray) -> np.ndarray:
    f = np.ascontiguousarray(polar_features, dtype="<f4").reshape(-1)
    if f.size == 0 or f.size % (2 * N_SUBCARRIERS):
        raise ValueError(f"a frame has A * {2 * N_SUBCARRIERS} features, got {f.size}")
    return f


@dataclass(frozen=True)
class Estimate:
    """One answer of ``/locate``: positions in m, covariance in m^2, latencies in ms."""

    timestamp: float
    raw_xy: tuple[float, float]
    filtered: tuple[float, float, float, float] | None
    covariance: list[list[float]] | None
    accepted: bool | None
    reinitialised: bool
    server_latency_ms: float
    round_trip_ms: float
    raw_std: tuple[float, float] | None = None  # the bundle's 1-sigma per axis, m
    raw_corr: float | None = None  # the correlation of its x and y errors, when the bundle has it
    heading: float | None = None  # rad, once the session has odometry
    wheel_scale: float | None = None  # the filter's true/assumed wheel radius, with odometry

    @classmethod
    def of(cls, data: dict[str, Any], round_trip_ms: float) -> Estimate:
        """An answer of ``/locate`` (or ``/stream``)."""
        filt, std = data.get("filtered"), data.get("raw_std")
        return cls(
            timestamp=float(data["timestamp"]),
            raw_xy=(float(data["raw"]["x"]), float(data["raw"]["y"])),
            filtered=(
                None
                if filt is None
                else (float(filt["x"]), float(filt["y"]), float(filt["vx"]), float(filt["vy"]))
            ),
            covariance=data.get("covariance"),
            accepted=data.get("accepted"),
            reinitialised=bool(data.get("reinitialised", False)),
            server_latency_ms=float(data["latency_ms"]),
            round_trip_ms=round_trip_ms,
            raw_std=None if std is None else (float(std["x"]), float(std["y"])),
            raw_corr=None if data.get("raw_corr") is None else float(data["raw_corr"]),
            heading=None if filt is None or "heading" not in filt else float(filt["heading"]),
            wheel_scale=(
                None if filt is None or "wheel_scale" not in filt else float(filt["wheel_scale"])
            ),
        )


class FrameStream:
    """One session's WebSocket (``/stream``): :meth:`send` frames, :meth:`receive` the answers
    in the order sent. Frames may be sent ahead of their answers (pipelining); the service then
    locates the waiting ones as one batch."""

    def __init__(
        self, base_url: str, query: dict[str, str], api_key: str | None, timeout_s: float
    ) -> None:
        from websockets.exceptions import InvalidStatus, WebSocketException
        from websockets.sync.client import connect

        scheme, rest = base_url.split("://", 1)
        self.url = f"{'wss' if scheme == 'https' else 'ws'}://{rest}/stream?{urlencode(query)}"
        self.timeout_s = timeout_s
        headers = {"X-API-Key": api_key} if api_key else None
        self._exit = ExitStack()  # websockets wants its connections entered as contexts
        try:
            self._ws = self._exit.enter_context(
                connect(
                    self.url,
                    additional_headers=headers,
                    open_timeout=timeout_s,
                    compression=None,
                    proxy=None,
                )
            )
        except InvalidStatus as exc:
            raise ServiceError(
                exc.response.status_code, _detail(bytes(exc.response.body or b"")), "/stream"
            ) from None
        except (OSError, TimeoutError, WebSocketException) as exc:
            raise ServiceError(0, f"cannot open {self.url}: {exc}", "/stream") from None

    def __enter__(self) -> FrameStream:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self._exit.close()

    def send(
        self, polar_features: np.ndarray, timestamp: float, odometry: Twist | None = None
    ) -> None:
        """Send one frame (polar features, the robot's odometry when given); do not wait."""
        message = stream_message(_features(polar_features).tobytes(), float(timestamp), odometry)
        self._ws.send(message)

    def receive(self) -> dict[str, Any]:
        """The next answer, as ``/locate``'s JSON plus ``seq``; an error raises ServiceError."""
        from websockets.exceptions import ConnectionClosed

        try:
            data: dict[str, Any] = orjson.loads(self._ws.recv(timeout=self.timeout_s))
        except ConnectionClosed as exc:
            close = exc.rcvd
            code, reason = (close.code, close.reason) if close else (0, "connection lost")
            status = code - 4000 if 4000 <= code < 5000 else 0  # a refusal after accepting
            raise ServiceError(status, reason or f"closed with code {code}", "/stream") from None
        except TimeoutError:
            raise ServiceError(0, f"no answer within {self.timeout_s:g} s", "/stream") from None
        if "status" in data:
            raise ServiceError(int(data["status"]), str(data["detail"]), "/stream")
        return data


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
        headers = {"X-API-Key": api_key} if api_key else {}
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
            raise ServiceError(response.status_code, _detail(response.content), route)
        return response

    # --- service --------------------------------------------------------------------------

    def wait_ready(self, timeout_s: float = 60.0, poll_s: float = 0.2) -> None:
        """Block until ``/readyz`` answers 200 (models loaded and warmed up)."""
        deadline = time.monotonic() + timeout_s
        last = "no answer"
        while time.monotonic() < deadline:
            try:
                response = self._http.get("/readyz")
                if response.status_code == 200:
                    return
                last = f"HTTP {response.status_code}: {response.text[:200]}"
            except httpx.HTTPError as exc:
                last = str(exc)
            time.sleep(poll_s)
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
        f = _features(polar_features)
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
                headers={"Content-Type": "application/octet-stream"},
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
                headers={"Content-Type": "application/json"},
            )
        round_trip_ms = (time.perf_counter() - start) * 1000.0
        return Estimate.of(orjson.loads(response.content), round_trip_ms)


def _retry_after(response: httpx.Response) -> float:
    """The server's Retry-After in seconds (capped), or a short default."""
    try:
        return min(max(float(response.headers.get("Retry-After", "")), 0.05), MAX_RETRY_WAIT_S)
    except ValueError:
        return MAX_RETRY_WAIT_S / 4


def _detail(body: bytes) -> str:
    """The ``detail`` of an error body ``{"detail": ...}``, else the body as text."""
    try:
        data = orjson.loads(body)
    except orjson.JSONDecodeError:
        return body.decode(errors="replace")
    return str(data.get("detail", data)) if isinstance(data, dict) else str(data)
