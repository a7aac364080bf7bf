"""Per-robot tracking filter: a constant-velocity Kalman filter over the HyNN estimates.

State ``[x, y, vx, vy]`` in metres and m/s (the dataset frame). The transition ``F(dt)`` comes
from the frame timestamps, so irregular frame rates are handled; in ``tuned`` mode ``Q`` is the
discretised white-noise acceleration model and every measurement goes through a chi-square
(Mahalanobis) gate, with a re-initialisation after ``reinit_after`` consecutive rejections (the
robot was kidnapped, or the filter lost it). ``paper`` mode reproduces the filter of
Ballesteros-Jerez et al. for comparison: ``P0 = diag(0, 0, 1000, 1000)``, ``Q = 0.5 I``,
``R = 40 I`` and no gate, which is why it cannot follow a kidnapping.

The filter is rebuilt from a plain :class:`FilterState` on every frame, so a session can live in
any store (in-process or Redis) and several workers can share it.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from filterpy.common import Q_discrete_white_noise
from filterpy.kalman import KalmanFilter

KalmanMode = Literal["tuned", "paper"]

#: Observation matrix: the HyNN measures position only.
H = np.array([[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0]])
#: The paper's constants (metres, per prediction step).
PAPER_P0 = np.diag([0.0, 0.0, 1000.0, 1000.0])
PAPER_Q = 0.5 * np.eye(4)
PAPER_R = 40.0 * np.eye(2)


class OutOfOrderError(ValueError):
    """A frame is older than the last frame the filter processed."""


@dataclass(frozen=True)
class KalmanConfig:
    """How one session filters its measurements."""

    mode: KalmanMode = "tuned"
    #: Variance of the white-noise acceleration, (m/s^2)^2 (``tuned`` mode).
    process_noise: float = 0.5
    #: Reject a measurement when its squared Mahalanobis distance exceeds this (chi-square,
    #: 2 dof: 9.21 is the 99 % quantile).
    gate_chi2: float = 9.21
    #: Re-initialise at the measurement after this many consecutive rejections.
    reinit_after: int = 3
    #: Initial velocity standard deviation, m/s, when the filter starts from a measurement.
    initial_speed_std: float = 1.0
    #: After a silence longer than this (s) the prediction means nothing: restart at the frame.
    max_gap_s: float = 60.0


@dataclass
class FilterState:
    """Everything needed to resume a filter: plain lists, so it serialises to JSON."""

    x: list[float] | None = None  # [x, y, vx, vy]; None until initialised
    P: list[list[float]] | None = None
    t: float | None = None  # timestamp of the last processed frame, s
    rejections: int = 0  # consecutive gate rejections

    @property
    def initialised(self) -> bool:
        return self.x is not None


@dataclass(frozen=True)
class StepResult:
    """What one frame did to the filter."""

    x: np.ndarray  # [4] posterior state
    P: np.ndarray  # [4, 4] posterior covariance
    accepted: bool  # the measurement corrected the state
    reinitialised: bool  # the filter was (re)started at this frame
    mahalanobis2: float | None  # squared Mahalanobis distance of the innovation


def transition(dt: float) -> np.ndarray:
    """Constant-velocity ``F(dt)`` for the state order ``[x, y, vx, vy]``."""
    F = np.eye(4)
    F[0, 2] = F[1, 3] = dt
    return F


def process_noise(dt: float, variance: float) -> np.ndarray:
    """White-noise acceleration ``Q(dt)`` in the state order ``[x, y, vx, vy]``."""
    # order_by_dim=False orders the state by derivative: [x, y, vx, vy], not [x, vx, y, vy].
    return Q_discrete_white_noise(dim=2, dt=dt, var=variance, block_size=2, order_by_dim=False)


@dataclass
class TrackFilter:
    """A filterpy ``KalmanFilter`` wrapped with timestamps, gating and re-initialisation.

    ``R`` is the measurement covariance in m^2 (the bundle's validation error covariance);
    ``paper`` mode ignores it and uses the paper's ``40 I``.
    """

    config: KalmanConfig
    R: np.ndarray
    state: FilterState = field(default_factory=FilterState)

    def __post_init__(self) -> None:
        self.R = PAPER_R if self.config.mode == "paper" else np.asarray(self.R, dtype=float)

    def set_pose(self, pose: list[float] | None) -> None:
        """Re-initialise: at ``pose`` ([x, y] or [x, y, vx, vy]) now, or at the next frame."""
        self.state = FilterState(t=self.state.t)
        if pose is not None:
            self._initialise(np.asarray(pose, dtype=float), exact=True)

    def _initialise(self, pose: np.ndarray, exact: bool = False) -> None:
        x = np.zeros(4)
        x[: pose.size] = pose
        if self.config.mode == "paper":
            P = PAPER_P0.copy()
        else:
            # A given pose is taken as (almost) exact, a measured one as uncertain as R; the
            # velocity is known only when the pose states it.
            P = np.zeros((4, 4))
            P[:2, :2] = 1e-6 * np.eye(2) if exact else self.R
            speed_var = 1e-6 if pose.size == 4 else self.config.initial_speed_std**2
            P[2:, 2:] = speed_var * np.eye(2)
        self.state.x = x.tolist()
        self.state.P = P.tolist()
        self.state.rejections = 0

    def _kalman(self, dt: float) -> KalmanFilter:
        kf = KalmanFilter(dim_x=4, dim_z=2)
        kf.x = np.asarray(self.state.x, dtype=float).reshape(4, 1)
        kf.P = np.asarray(self.state.P, dtype=float)
        kf.F = transition(dt)
        paper = self.config.mode == "paper"
        kf.Q = PAPER_Q if paper else process_noise(dt, self.config.process_noise)
        kf.H = H
        kf.R = self.R
        return kf

    def step(self, z: np.ndarray, t: float) -> StepResult:
        """Predict to ``t`` and (unless gated out) correct with the measured position ``z``."""
        z = np.asarray(z, dtype=float).reshape(2)
        last = self.state.t
        if last is not None and t < last:
            raise OutOfOrderError(f"frame timestamp {t} s is older than the last one, {last} s")
        dt = 0.0 if last is None else t - last
        self.state.t = t
        if not self.state.initialised or dt > self.config.max_gap_s:
            self._initialise(z)
            return self._result(accepted=True, reinitialised=True, d2=None)

        kf = self._kalman(dt)
        kf.predict()
        y = z.reshape(2, 1) - H @ kf.x
        S = H @ kf.P @ H.T + kf.R
        d2 = float((y.T @ np.linalg.solve(S, y)).item())
        gated = self.config.mode == "tuned" and d2 > self.config.gate_chi2
        if gated:
            self.state.rejections += 1
            if self.state.rejections >= self.config.reinit_after:
                self._initialise(z)  # lost (kidnapped): restart at the measurement
                return self._result(accepted=True, reinitialised=True, d2=d2)
            self._store(kf)
            return self._result(accepted=False, reinitialised=False, d2=d2)
        kf.update(z.reshape(2, 1))
        self._store(kf)
        self.state.rejections = 0
        return self._result(accepted=True, reinitialised=False, d2=d2)

    def _store(self, kf: KalmanFilter) -> None:
        self.state.x = kf.x.reshape(4).tolist()
        self.state.P = kf.P.tolist()

    def _result(self, accepted: bool, reinitialised: bool, d2: float | None) -> StepResult:
        return StepResult(
            x=np.asarray(self.state.x),
            P=np.asarray(self.state.P),
            accepted=accepted,
            reinitialised=reinitialised,
            mahalanobis2=d2,
        )
