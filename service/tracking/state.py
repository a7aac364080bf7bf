"""What a session keeps of its filter and what one frame returns: plain records.

:class:`FilterState` is all of a filter between frames, in plain lists, so that a session can
live in any store (in-process or Redis, as JSON) and several workers can share it; the filter is
rebuilt from it on every frame. :func:`upgrade` and :func:`current_fixes` read the states that
earlier layouts stored.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from service.tracking import motion

MotionModel = Literal["constant_velocity", "unicycle"]

#: Length of a kept fix (see :attr:`FilterState.recent_fixes`).
FIX_FIELDS = 6


@dataclass(frozen=True)
class Odometry:
    """A twist as nav_msgs/Odometry carries it: forward speed and turn rate with variances."""

    v: float  # m/s, along the heading
    omega: float  # rad/s, counter-clockwise
    v_var: float  # (m/s)^2
    omega_var: float  # (rad/s)^2

    def __post_init__(self) -> None:
        values = (self.v, self.omega, self.v_var, self.omega_var)
        if not all(math.isfinite(v) for v in values):
            raise ValueError("odometry values must be finite")
        if not (self.v_var > 0 and self.omega_var > 0):
            raise ValueError("odometry variances must be positive")


@dataclass
class LeftTrack:
    """A track a re-localisation left (a unicycle's 6 states, or a constant-velocity track's
    4): its state, the fixes it held, and how much better than the new track (log-likelihood
    ratio) the fixes since explained it."""

    x: list[float]
    P: list[list[float]]
    recent_fixes: list[list[float]]
    llr: float = 0.0
    fixes: int = 0


@dataclass
class ParticleState:
    """The ``mcl`` mode's cloud between frames (:mod:`service.tracking.mcl_cloud`), compact:
    float32 arrays as base64 text, which both stores keep as one JSON string."""

    #: ``[5, N]`` float32, column by column: x, y (m), heading (rad), speed along it (m/s),
    #: wheel scale.
    particles: str = ""
    weights: str = ""  # ``[N]`` float32, summing to 1
    #: The generator's state (PCG64's ``state:inc:has_uint32:uinteger``, hex integers).
    rng: str = ""
    #: Augmented MCL's short and long averages of the fixes' mean likelihood (0: none yet).
    short: float = 0.0
    long: float = 0.0
    #: The latest twist ``[v, omega, v_var, omega_var]``: the cloud moves by it until the next.
    twist: list[float] | None = None
    #: How many particles, at the end of the arrays, the last fix injected.
    injected: int = 0


@dataclass
class AdaptiveState:
    """The ``adaptive`` mode's online estimates (:mod:`service.tracking.adaptive`): a property
    of the model and the site, so they outlive a re-localisation or a reset."""

    #: The fixes' error covariance over the one they state, as their innovations tell it.
    r_scale: float = 1.0
    #: The estimated white-noise acceleration variance, (m/s^2)^2; None: ``process_noise``.
    q: float | None = None
    fixes: int = 0  # fixes the estimates have seen
    last_fix_t: float | None = None  # s


@dataclass
class FilterState:
    """Everything needed to resume a filter: plain lists, so it serialises to JSON."""

    #: The motion model's state: ``[x, y, vx, vy]`` or ``[x, y, heading, v, omega, scale]``; None
    #: until initialised.
    x: list[float] | None = None
    P: list[list[float]] | None = None
    t: float | None = None  # timestamp of the last processed frame, s
    rejections: int = 0  # consecutive fixes rejected by the gate
    model: MotionModel = "constant_velocity"
    #: The wheel scale as last estimated (mean, variance): a property of the robot, so it
    #: outlives a re-localisation or a reset. None: the prior.
    wheel_scale: list[float] | None = None
    #: The newest fixes (tuned mode), ``[innovation x, innovation y, R00, R01, R11, k]``
    #: each: the innovation against the prediction, the fix's own covariance and how many
    #: times that covariance its error looked (:func:`~service.tracking.fixes.misfit`). The
    #: evidence of a kidnapping and of the fixes' misfit.
    recent_fixes: list[list[float]] = field(default_factory=list)
    fixes: int = 0  # fixes since the filter started (at a pose or a first fix)
    #: While the unicycle's heading is unknown: ``(weight, x, P)`` per heading hypothesis
    #: (:attr:`FilterTuning.heading_hypotheses`), ``x`` and ``P`` above their moments.
    hypotheses: list[tuple[float, list[float], list[list[float]]]] = field(default_factory=list)
    #: The odometry track the latest re-localisation left, while the fixes judge it.
    left_track: LeftTrack | None = None
    #: How many times its stated covariance each of the latest fixes looked to err
    #: (:func:`~service.tracking.fixes.fix_misfit`, at most
    #: :data:`~service.tracking.fixes.FIT_FIXES`): whether the bundle's stated errors hold on
    #: these frames. Kept through re-localisations and resets, since a model that does not fit
    #: the site keeps not fitting it.
    fit: list[float] = field(default_factory=list)
    #: The ``mcl`` mode's particles; ``x`` and ``P`` then hold the cloud's moments
    #: ``[x, y, vx, vy]`` (constant-velocity layout, whatever moves the cloud).
    cloud: ParticleState | None = None
    #: The ``adaptive`` mode's estimates (None: none yet, and in the other modes).
    adaptive: AdaptiveState | None = None

    @property
    def initialised(self) -> bool:
        return self.x is not None

    def position_velocity(self) -> list[float] | None:
        """``[x, y, vx, vy]`` whatever the motion model (None until initialised)."""
        if self.x is None:
            return None
        if self.model == "unicycle":
            vx, vy = motion.unicycle_velocity(self.x)
            return [self.x[0], self.x[1], vx, vy]
        return list(self.x)


def upgrade(state: FilterState, scale_prior_var: float) -> None:
    """Bring the motion model's state of an earlier layout to today's, in place (today's is left
    as it is).

    The layouts are told apart by their shape, so a stored state carries no version: a unicycle
    state of five components (stored before the wheel scale joined it) gets the scale at its
    prior ``scale_prior_var``. Kept fixes of an earlier layout are left where they are and
    skipped where they are read (:func:`current_fixes`); fields of models since removed (the
    IMM's ``mode_*``) are ignored when the record is read."""
    if (
        state.model == "unicycle"
        and state.x is not None
        and state.P is not None
        and len(state.x) == 5
    ):
        state.x = [*state.x, 1.0]
        state.P = [[*row, 0.0] for row in state.P] + [[0.0] * 5 + [scale_prior_var]]


def current_fixes(state: FilterState) -> list[list[float]]:
    """The kept fixes of today's layout: those of five numbers (stored before each fix kept its
    own misfit) are skipped, and gone from the state once the next fix is kept."""
    return [f for f in state.recent_fixes if len(f) == FIX_FIELDS]


@dataclass(frozen=True)
class StepResult:
    """What one frame did to the filter."""

    x: np.ndarray  # [4] posterior position and velocity [x, y, vx, vy]
    P: np.ndarray  # posterior covariance of the model's state ([:2, :2] is the position's)
    accepted: bool  # the fix corrected the state (False also when the frame had no fix)
    reinitialised: bool  # the filter was (re)started at this frame
    mahalanobis2: float | None  # squared Mahalanobis distance of the fix's innovation
    heading: float | None = None  # rad, unicycle model only
    #: True over assumed wheel radius as the fixes tell it (unicycle model only)
    wheel_scale: float | None = None
    #: the filter went back to the track its latest re-localisation left (:class:`LeftTrack`)
    reverted: bool = False
    #: the model's health figure of an accepted fix that did not re-localise: its normalised
    #: innovation squared (``mahalanobis2``); None for any other frame, and in the ``paper`` and
    #: ``mcl`` modes (a re-localisation's distance tells how far the robot went, not how the
    #: model errs: docs/decisions/016-model-health-nis.md)
    fix_nis: float | None = None
    #: the share of the session's fixes outside their stated 95 % ellipse, from how far its
    #: latest ones erred (None: too few; :func:`~service.tracking.fixes.outside_share`)
    fixes_outside: float | None = None
    #: the answer of a frame sent again (a retry), not a new step: counted in no statistic
    replayed: bool = False
    #: ``[K, 2]`` points of the particle cloud for the live map (``mcl`` mode only), m
    cloud: np.ndarray | None = None
