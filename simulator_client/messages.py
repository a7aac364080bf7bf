"""What travels between a robot and the service over either transport: a frame's features, the
robot's odometry, an answer and an error. Positions are metres in the dataset frame, timestamps
seconds, as the API defines them.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import orjson

from csi.geometry import N_SUBCARRIERS
from wire import ODOMETRY_FIELDS, ODOMETRY_QUERY


class ServiceError(RuntimeError):
    """The service answered with an error; ``detail`` is its message."""

    def __init__(self, status: int, detail: str, route: str) -> None:
        super().__init__(f"{route}: HTTP {status}: {detail}")
        self.status = status
        self.detail = detail


@dataclass(frozen=True)
class Twist:
    """Wheel odometry as nav_msgs/Odometry's twist carries it (the API's ``odometry``)."""

    v: float  # m/s, twist.linear.x
    omega: float  # rad/s, twist.angular.z
    v_var: float  # (m/s)^2, twist.covariance[0]
    omega_var: float  # (rad/s)^2, twist.covariance[35]

    def fields(self) -> tuple[float, float, float, float]:
        """The values in the order of :data:`wire.ODOMETRY_FIELDS`."""
        return (self.v, self.omega, self.v_var, self.omega_var)

    def to_json(self) -> dict[str, float]:
        return dict(zip(ODOMETRY_FIELDS, self.fields(), strict=True))

    def to_query(self) -> dict[str, str]:
        return {k: repr(float(v)) for k, v in zip(ODOMETRY_QUERY, self.fields(), strict=True)}


def frame_features(polar_features: np.ndarray) -> np.ndarray:
    """A frame's polar features as flat little-endian float32, its size checked."""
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
    misfit: bool | None = None  # the session's fixes err beyond what they state (None: no verdict)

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
            misfit=data.get("misfit"),
        )


def error_detail(body: bytes) -> str:
    """The ``detail`` of an error body ``{"detail": ...}``, else the body as text."""
    try:
        data = orjson.loads(body)
    except orjson.JSONDecodeError:
        return body.decode(errors="replace")
    return str(data.get("detail", data)) if isinstance(data, dict) else str(data)
