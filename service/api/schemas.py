"""Request and response models of the HTTP API (pydantic v2), in metres and seconds.

Positions are in the KU Leuven dataset frame (x along the ULA, y away from it), REP-103 style
units. The CSI of a frame is ``[A][100]`` per component, either modulus + argument (radians) or
real + imaginary. For speed the CSI arrays of ``/locate`` are not validated by pydantic (12,800
Python floats cost more than the model): :mod:`service.api.payloads` turns them into numpy
arrays and checks shape and finiteness itself; these models still describe them for the OpenAPI
schema.
"""

from __future__ import annotations

from dataclasses import asdict
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from csi.geometry import N_ANTENNAS
from csi.paper import ArrayName
from service.observability import CALIBRATION_WINDOW, DRIFT_MIN_FIXES
from service.tracking import state as filter_state
from service.tracking.area import MAX_VERTICES, Area
from service.tracking.config import KalmanConfig, KalmanMode

#: Numbers as JSON Schema has them: ``true`` is none (strict: no coercion from booleans or
#: strings; an integer is still a valid float).
FiniteFloat = Annotated[float, Field(allow_inf_nan=False, strict=True)]

#: Positions and areas lie within this many metres of the dataset's origin: far more than any
#: building or site, and a bound on what a client can make the filter compute with.
MAX_COORDINATE_M = 1e4
#: Speeds are at most this, m/s: far more than any indoor robot.
MAX_SPEED_M_S = 100.0
#: Timestamps are seconds in [0, this]: Unix time reaches it in the year 2286, so a session on a
#: Unix clock (or a clock since boot) always has room for a later frame, while a clock in
#: milliseconds (1.7e12 today) is refused instead of being read as seconds and running a
#: session's clock into the bound.
MAX_TIMESTAMP_S = 1e10
#: The largest magnitude of a CSI value: features are float32.
FLOAT32_MAX = 3.4028234663852886e38

Coordinate = Annotated[FiniteFloat, Field(ge=-MAX_COORDINATE_M, le=MAX_COORDINATE_M)]
Speed = Annotated[FiniteFloat, Field(ge=-MAX_SPEED_M_S, le=MAX_SPEED_M_S)]


def _no_bool(value: object) -> object:
    """Integers as JSON Schema has them: ``8`` and ``8.0``, but not ``true``."""
    if isinstance(value, bool):
        raise ValueError("a boolean is not an integer")
    return value


Matrix = list[list[float]]


class Strict(BaseModel):
    """Request models: no unknown fields."""

    model_config = ConfigDict(extra="forbid")


# --- sessions ---------------------------------------------------------------------------------


#: The filter's defaults are :class:`service.tracking.config.KalmanConfig`'s; the API only
#: documents them.
_KALMAN = KalmanConfig()


class KalmanOptions(Strict):
    enabled: bool = Field(
        default=True, description="Filter the estimates (false: raw estimates only)."
    )
    mode: KalmanMode = Field(
        default=_KALMAN.mode,
        description="'tuned' (gated), 'paper' (the paper's), 'adaptive' (tuned with its fix "
        "scale and process noise estimated from the session's innovations) or 'mcl' (a particle "
        "filter: Monte Carlo localisation; gate_chi2, reinit_after and jump_chi2 do not apply).",
    )
    process_noise: FiniteFloat = Field(
        default=_KALMAN.process_noise,
        gt=0.0,
        le=1e6,
        description="White-noise acceleration variance, (m/s^2)^2.",
    )
    gate_chi2: FiniteFloat = Field(
        default=_KALMAN.gate_chi2,
        gt=0.0,
        le=1e9,
        description="Mahalanobis gate, chi-square with 2 dof (99 %: 9.21).",
    )
    reinit_after: int = Field(
        default=_KALMAN.reinit_after,
        ge=1,
        le=1000,
        description="Re-localise when this many consecutive fixes are rejected and agree with "
        "each other, away from the track (a kidnapping); scattered outliers never do.",
    )
    jump_chi2: FiniteFloat = Field(
        default=_KALMAN.jump_chi2,
        gt=0.0,
        le=1e12,
        description="Re-localise at a single rejected fix this far from the track (squared "
        "Mahalanobis distance, chi-square with 2 dof), when it also jumped away from the fixes "
        "before it; 1e12: never.",
    )
    initial_speed_std: FiniteFloat = Field(
        default=_KALMAN.initial_speed_std,
        gt=0.0,
        le=1e3,
        description="Velocity std at a (re)start, m/s.",
    )
    max_gap_s: FiniteFloat = Field(
        default=_KALMAN.max_gap_s,
        gt=0.0,
        le=1e9,
        description="Restart after a silence longer than this, s.",
    )

    _integers = field_validator("reinit_after", mode="before")(_no_bool)

    @classmethod
    def of(cls, config: KalmanConfig, enabled: bool = True) -> KalmanOptions:
        return cls(enabled=enabled, **asdict(config))

    def config(self) -> KalmanConfig:
        """The filter's configuration (everything but ``enabled``)."""
        return KalmanConfig(**self.model_dump(exclude={"enabled"}))


_M = f"m, |value| <= {MAX_COORDINATE_M:g}"
_M_S = f"m/s, |value| <= {MAX_SPEED_M_S:g}"


class Pose(Strict):
    x: Coordinate = Field(description=_M)
    y: Coordinate = Field(description=_M)
    vx: Speed | None = Field(default=None, description=f"{_M_S} (with vy)")
    vy: Speed | None = Field(default=None, description=f"{_M_S} (with vx)")
    yaw: FiniteFloat | None = Field(
        default=None,
        ge=-10.0,
        le=10.0,
        description="Heading, rad counter-clockwise from +x (for a robot that sends odometry).",
    )

    def as_list(self) -> list[float]:
        if self.vx is not None and self.vy is not None:
            return [self.x, self.y, self.vx, self.vy]
        return [self.x, self.y]


#: The smallest odometry variance taken: a subnormal one (5e-324) makes the filter's matrices
#: singular, and no wheel encoder is that certain.
MIN_VARIANCE = 1e-12


class Odometry(Strict):
    """Wheel odometry as nav_msgs/Odometry's twist carries it: forward speed and turn rate
    (``twist.twist.linear.x``, ``twist.twist.angular.z``) with their variances
    (``twist.covariance[0]`` and ``[35]``)."""

    v: FiniteFloat = Field(ge=-10.0, le=10.0, description="Forward speed, m/s.")
    omega: FiniteFloat = Field(
        ge=-100.0, le=100.0, description="Turn rate, rad/s, counter-clockwise."
    )
    v_var: FiniteFloat = Field(
        ge=MIN_VARIANCE, le=1e6, description="Variance of v, (m/s)^2, at least 1e-12."
    )
    omega_var: FiniteFloat = Field(
        ge=MIN_VARIANCE, le=1e6, description="Variance of omega, (rad/s)^2, at least 1e-12."
    )

    def to_filter(self) -> filter_state.Odometry:
        return filter_state.Odometry(self.v, self.omega, self.v_var, self.omega_var)


Point = tuple[Coordinate, Coordinate]


class AreaSpec(Strict):
    """Where the robot can be: a box (``x_min < x_max``, ``y_min < y_max``) or a simple polygon
    (its vertices enclose a surface, none repeated, no two edges crossing or touching but at
    their shared corner), m; filtered positions stay inside."""

    box: tuple[Coordinate, Coordinate, Coordinate, Coordinate] | None = Field(
        default=None, description=f"[x_min, y_min, x_max, y_max], {_M}."
    )
    polygon: list[Point] | None = Field(
        default=None,
        min_length=3,
        max_length=MAX_VERTICES,
        description=f"Vertices [[x, y], ...] in order (either orientation), {_M}; at most "
        f"{MAX_VERTICES}, none repeated, the edges not crossing.",
    )

    @model_validator(mode="after")
    def _one_shape(self) -> AreaSpec:
        if (self.box is None) == (self.polygon is None):
            raise ValueError("give exactly one of box or polygon")
        self.to_area()  # a degenerate shape is refused here, with Area's message
        return self

    def to_area(self) -> Area:
        if self.box is not None:
            return Area.box(*self.box)
        assert self.polygon is not None
        return Area(tuple(self.polygon))


#: How a request names a model.
MODEL_NAME = (
    "A model id (its current version) or 'id@version' (that version, while it is loaded; "
    "see GET /models)."
)


class SessionCreate(Strict):
    model: str | None = Field(
        default=None,
        max_length=200,
        description=f"{MODEL_NAME} The session keeps the version it starts with.",
    )
    array: ArrayName | None = Field(default=None, description="Array configuration.")
    n_antennas: int | None = Field(
        default=None, ge=1, le=N_ANTENNAS, description="Antennas the robot sends."
    )
    kalman: KalmanOptions = Field(default_factory=KalmanOptions)
    initial_pose: Pose | None = Field(default=None, description="Start pose, taken as exact.")
    area: AreaSpec | None = Field(
        default=None, description="The area the robot moves in; filtered positions stay inside."
    )

    _integers = field_validator("n_antennas", mode="before")(_no_bool)


class SessionReset(Strict):
    pose: Pose | None = Field(
        default=None, description="Re-initialise here; none: at the next frame."
    )
    model: str | None = Field(
        default=None,
        max_length=200,
        description=f"{MODEL_NAME} Move the session to it; none: the session keeps its "
        "version, or moves to its model's current one when its version is no longer served.",
    )


class FilteredState(BaseModel):
    x: float
    y: float
    vx: float
    vy: float
    heading: float | None = Field(
        default=None, description="rad, once the session has odometry (the unicycle model)."
    )
    wheel_scale: float | None = Field(
        default=None,
        description="Once the session has odometry: the filter's estimate of the true wheel "
        "radius over the one the odometry assumes (1.02: the robot covers 2 % more than its "
        "odometry says), learnt from the CSI fixes.",
    )
    cloud: list[list[float]] | None = Field(
        default=None,
        description="'mcl' sessions: 64 points [[x, y], ...] (m) drawn from the particle cloud "
        "by weight, for a map.",
    )


class SessionInfo(BaseModel):
    session_id: str
    model_id: str
    model_version: str | None = Field(
        description="The version the session is pinned to (null: a session stored before "
        "versions, served by the current one and pinned at its next frame)."
    )
    n_antennas: int
    kalman: KalmanOptions
    created_at: float = Field(description="Unix time, s.")
    last_timestamp: float | None = Field(description="Timestamp of the last frame, s.")
    frames: int
    accepted: int
    rejected: int
    state: FilteredState | None
    covariance: Matrix | None = Field(description="2 x 2 position covariance, m^2.")
    fixes_outside: float | None = Field(
        default=None,
        description="The share of the latest fixes outside their stated 95 % ellipse, as in "
        "the frames' answers (null before 6 fixes, and without the tuned filter).",
    )
    misfit: bool | None = Field(
        default=None, description="More than half of them: the bundle does not fit the frames."
    )


# --- models and errors ---------------------------------------------------------------------


class DriftLimits(BaseModel):
    """What a model's window is judged by: the same figures as the NIS-drift alert's."""

    expected_mean_nis: float = Field(description="A calibrated model's mean NIS (2).")
    expected_inside_95: float = Field(description="A calibrated model's share inside (0.95).")
    mean_nis_range: tuple[float, float] = Field(description="A mean NIS outside drifts.")
    min_inside_95: float = Field(description="A share inside under this drifts.")
    min_fixes: int = Field(description="Fewer fixes in the window tell nothing yet.")


class LiveCalibration(BaseModel):
    """This model version's latest accepted fixes as the tuned filter saw them, each worker's
    window pooled over the replica's workers."""

    fixes: int = Field(
        description=f"Accepted fixes in the window (at most {CALIBRATION_WINDOW:,})."
    )
    mean_nis: float = Field(description="Their mean NIS: about 2 while the stated errors hold.")
    inside_95: float = Field(
        description="The share of their NIS within the 95 % quantile: 0.95 then."
    )
    verdict: Literal["fits", "drifting", "too_few_fixes"] = Field(
        description="drifting: the mean NIS outside `limits.mean_nis_range` or the share "
        f"inside under `limits.min_inside_95`; too_few_fixes under {DRIFT_MIN_FIXES}."
    )
    limits: DriftLimits


class ModelInfo(BaseModel):
    model_id: str
    version: str = Field(
        description="The manifest's declared version, else the first 12 hex digits of the "
        "sha256 of its manifest.json; name it as 'model_id@version'."
    )
    current: bool = Field(description="Is this the version the model id names?")
    array: str
    n_antennas: int
    feature_layout: str
    variant: str
    variants: list[str]
    validation_error_covariance_mm2: Matrix
    test_metrics: dict[str, object]
    training: dict[str, object]
    live_calibration: LiveCalibration | None = Field(
        default=None,
        description="How this version's latest fixes fitted what it states, over the replica's "
        "workers, to compare with its test figures (null before the tuned filter accepted any).",
    )


class Problem(BaseModel):
    """Every error: what is wrong and what to fix."""

    detail: str
