"""Request and response models of ``/locate``, ``/locate/batch`` and a session's odometry, in
metres and seconds (the common types: :mod:`service.api.schemas`). For speed the CSI arrays are not
validated by pydantic: :mod:`service.api.payloads` turns them into numpy arrays and checks them;
these models describe them for the OpenAPI schema."""

from __future__ import annotations

from typing import Annotated

from pydantic import BaseModel, Field

from csi.paper import ArrayName
from service.api.schemas import (
    FLOAT32_MAX,
    MAX_TIMESTAMP_S,
    FilteredState,
    FiniteFloat,
    Matrix,
    Odometry,
    Strict,
)

#: A CSI value: finite as a float32 (larger magnitudes are refused, not turned into Inf).
Float32 = Annotated[float, Field(ge=-FLOAT32_MAX, le=FLOAT32_MAX)]
CsiRows = Annotated[
    list[Annotated[list[Float32], Field(min_length=100, max_length=100)]],
    Field(min_length=1, max_length=64),
]
ModulusRows = Annotated[
    list[Annotated[list[Annotated[Float32, Field(ge=0.0)]], Field(min_length=100, max_length=100)]],
    Field(min_length=1, max_length=64),
]


class PolarCsi(Strict):
    """One frame's CSI as modulus and argument, each [A][100]."""

    modulus: ModulusRows
    argument: CsiRows = Field(description="radians")


class CartesianCsi(Strict):
    """One frame's CSI as real and imaginary parts, each [A][100]."""

    real: CsiRows
    imag: CsiRows


CsiFrame = PolarCsi | CartesianCsi


#: An identifier: not blank (at least one non-space character).
Identifier = Annotated[str, Field(max_length=200, pattern=r"\S")]


class LocateMeta(Strict):
    session_id: Identifier | None = Field(
        default=None, description="Session (omit for a stateless raw estimate)."
    )
    model: Identifier | None = Field(
        default=None,
        description="Model id or 'id@version' (stateless calls; a session's frames go to its "
        "own version).",
    )
    array: ArrayName | None = Field(default=None, description="Array (stateless).")


Timestamp = Annotated[
    FiniteFloat,
    Field(
        ge=0.0,
        le=MAX_TIMESTAMP_S,
        description=f"s, in [0, {MAX_TIMESTAMP_S:,.0f}] (Unix time reaches the bound in 2286; a "
        "clock in milliseconds is out of range)",
    ),
]


class FrameMeta(Strict):
    timestamp: Timestamp | None = Field(
        default=None,
        description=f"Frame time, s, in [0, {MAX_TIMESTAMP_S:,.0f}]: required in a session (it "
        "orders the frames, and the same timestamp with the same features is a retry, answered "
        "as before; with others, a 409); a stateless frame without one is answered at 0.",
    )
    odometry: Odometry | None = Field(
        default=None, description="The robot's wheel odometry at the frame's time."
    )


class LocateFrame(FrameMeta):
    csi: CsiFrame


class LocateRequest(LocateMeta, LocateFrame):
    """One frame (``application/json`` or ``application/msgpack``)."""


class LocateBatchRequest(LocateMeta):
    """Many frames: stateless, or one session's frames in timestamp order."""

    frames: list[LocateFrame] = Field(min_length=1)


class Position(BaseModel):
    x: float
    y: float


class LocateResult(BaseModel):
    timestamp: float
    raw: Position = Field(description="The HyNN estimate, m.")
    raw_std: Position | None = Field(
        default=None,
        description="The estimate's per-axis standard deviation, m, from the bundle's own "
        "calibrated uncertainty output (null for bundles without one); with raw_corr, the "
        "filter's R.",
    )
    raw_corr: float | None = Field(
        default=None,
        description="The correlation of the estimate's x and y errors, in (-1, 1), from the "
        "bundle's graph (null for bundles without it: then the errors are taken as "
        "uncorrelated). An array places a source by its angle far better than by its range, "
        "so the errors lie along the line to the array.",
    )
    filtered: FilteredState | None = Field(description="Kalman state (sessions with a filter).")
    covariance: Matrix | None = Field(description="2 x 2 position covariance, m^2.")
    accepted: bool | None = Field(description="Did the gate accept the measurement?")
    reinitialised: bool = False
    reverted: bool = Field(
        default=False,
        description="The filter went back to the track its latest re-localisation left: the "
        "fixes since showed that the ones it re-localised at had erred alike, not that the "
        "robot was moved (sessions with odometry). The position jumps, as at a "
        "re-localisation.",
    )
    mahalanobis2: float | None = None
    fixes_outside: float | None = Field(
        default=None,
        description="The tuned filter: the share of the session's fixes outside their stated "
        "95 % ellipse around the truth, estimated from how far its latest ones (up to 12) "
        "erred from the track; 0.05 while the bundle's stated errors hold. Null before 6 "
        "fixes.",
    )
    misfit: bool | None = Field(
        default=None,
        description="More than half of those fixes fell outside their ellipses: the bundle's "
        "stated errors do not hold on these frames (another site, or CSI unlike its "
        "training), so its positions may be far off while stating centimetres; the filter "
        "weighs the fixes by how far they err rather than by what they state. Null before 6 "
        "fixes.",
    )


class OdometryUpdate(Odometry):
    """An odometry-only update of a session, between CSI frames (robots publish odometry at
    10-50 Hz and CSI at a few Hz)."""

    timestamp: Timestamp = Field(
        description=f"Time of the twist, s, in [0, {MAX_TIMESTAMP_S:,.0f}] (the frames' clock)."
    )


class OdometryResult(BaseModel):
    timestamp: float
    filtered: FilteredState | None = Field(description="Kalman state (sessions with a filter).")
    covariance: Matrix | None = Field(description="2 x 2 position covariance, m^2.")


class LocateResponse(LocateResult):
    model_id: str
    model_version: str = Field(description="The version that located the frame.")
    session_id: str | None
    latency_ms: float = Field(description="Server-side time for this request.")


class LocateBatchResponse(BaseModel):
    model_id: str
    model_version: str = Field(description="The version that located the frames.")
    session_id: str | None
    results: list[LocateResult]
    latency_ms: float
