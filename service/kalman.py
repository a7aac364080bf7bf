"""Per-robot tracking filter over the HyNN fixes, with or without wheel odometry.

Two modes:

- ``tuned`` (ours): without odometry a constant-velocity filter, state ``[x, y, vx, vy]``; from
  the first frame that carries odometry on, a unicycle EKF, state ``[x, y, heading, v, omega]``,
  whose twist (``v``, ``omega``) the odometry measures (:mod:`service.motion`). Prediction over
  the real time between frames (``dt`` from the timestamps, so irregular rates are handled). A
  CSI fix corrects the position unless its squared Mahalanobis distance exceeds ``gate_chi2``;
  rejected fixes are kept, and the filter re-localises at them only when ``reinit_after`` of
  them agree with each other (a kidnapped robot: the fixes are consistent, the track is not),
  never after a run of scattered outliers. With an :class:`~service.area.Area` the filtered
  position never leaves it.
- ``paper``: the filter of Ballesteros-Jerez et al. reproduced: constant velocity from the
  given start pose, ``P0 = diag(0, 0, 1000, 1000)``, ``Q = 0.5 I``, ``R = 40 I`` (mm^2, here in
  m^2), no gate; before each update one prediction per simulator step (0.086 s) elapsed since
  the last frame, each with the filter's own ``dt`` of 0.016 s (the paper's mismatch).

The filter is rebuilt from a plain :class:`FilterState` on every frame, so a session can live in
any store (in-process or Redis) and several workers can share it.
"""

from __future__ import annotations

import math
import statistics
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from csi import paper
from service import motion
from service.area import Area

KalmanMode = Literal["tuned", "paper"]
MotionModel = Literal["constant_velocity", "unicycle"]

_MM2 = 1e-6  # mm^2 -> m^2
#: The paper's constants in metres (its P0, Q and R are in mm^2).
PAPER_P0 = np.diag(paper.KALMAN_P0_DIAG) * _MM2
PAPER_Q = paper.KALMAN_Q_SCALE * _MM2 * np.eye(4)
PAPER_R = paper.KALMAN_R_SCALE * _MM2 * np.eye(2)
#: Observation matrix of a CSI fix in the constant-velocity state (position only).
H = np.eye(2, 4)


class OutOfOrderError(ValueError):
    """A frame is older than the last frame the filter processed."""


def check_order(last: float | None, t: float) -> None:
    """Frames of a session come in timestamp order: raise :class:`OutOfOrderError` if not."""
    if last is not None and t < last:
        raise OutOfOrderError(f"frame timestamp {t} s is older than the last one, {last} s")


class NotInitialisedError(ValueError):
    """Odometry alone cannot start a filter: it needs a CSI fix or a pose first."""


@dataclass(frozen=True)
class KalmanConfig:
    """How one session filters its measurements."""

    mode: KalmanMode = "tuned"
    #: Variance of the white-noise acceleration, (m/s^2)^2 (``tuned``, without odometry).
    process_noise: float = 0.02
    #: Reject a fix when its squared Mahalanobis distance exceeds this (chi-square, 2 dof:
    #: 9.21 is the 99 % quantile).
    gate_chi2: float = 9.21
    #: Re-localise once this many rejected fixes agree with each other.
    reinit_after: int = 2
    #: Initial velocity standard deviation, m/s, when the filter starts from a measurement.
    initial_speed_std: float = 1.0
    #: After a silence longer than this (s) the prediction means nothing: restart at the frame.
    max_gap_s: float = 60.0


@dataclass(frozen=True)
class FilterTuning:
    """The tuned filter's fixed choices: the unicycle's process noise and the kidnapping test."""

    #: Linear acceleration variance, (m/s^2)^2.
    accel_var: float = 0.05
    #: Angular acceleration variance, (rad/s^2)^2.
    alpha_var: float = 4.0
    #: Heading variance, rad^2, when the heading is not known (uniform on the circle).
    unknown_heading_var: float = math.pi**2 / 3
    #: Chi-square threshold of the kidnapping test's group comparisons (2 dof; 99.99 %).
    kidnap_chi2: float = 18.42
    #: Without odometry: the cruising model's white-noise acceleration variance, (m/s^2)^2
    #: (``process_noise`` is the manoeuvring model's), and how long either lasts on average, s.
    cruise_accel_var: float = 1e-5
    mode_dwell_s: float = 4.0
    #: A fix's errors are correlated from frame to frame (the model errs alike at nearby
    #: places), so consecutive fixes carry less information than independent ones: the update
    #: weighs them with this multiple of their covariance. The gate and the kidnapping test,
    #: which judge one fix or a few, use the covariance itself.
    fix_covariance_scale: float = 8.0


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
class FilterState:
    """Everything needed to resume a filter: plain lists, so it serialises to JSON."""

    #: The motion model's state: ``[x, y, vx, vy]`` or ``[x, y, heading, v, omega]``; None
    #: until initialised.
    x: list[float] | None = None
    P: list[list[float]] | None = None
    t: float | None = None  # timestamp of the last processed frame, s
    rejections: int = 0  # consecutive fixes rejected by the gate
    model: MotionModel = "constant_velocity"
    #: The newest fixes, ``[x, y, t, innovation x, innovation y, R00, R01, R11]`` each
    #: (``2 * reinit_after`` of them, with their own covariance): the evidence of a
    #: kidnapping (tuned mode).
    recent_fixes: list[list[float]] = field(default_factory=list)
    #: The interacting models of the constant-velocity filter (tuned mode): each one's state,
    #: covariance and probability, cruising (low process noise) first.
    mode_x: list[list[float]] = field(default_factory=list)
    mode_P: list[list[list[float]]] = field(default_factory=list)
    mode_mu: list[float] = field(default_factory=list)

    @property
    def initialised(self) -> bool:
        return self.x is not None

    def position_velocity(self) -> list[float] | None:
        """``[x, y, vx, vy]`` whatever the motion model (None until initialised)."""
        if self.x is None:
            return None
        if self.model == "unicycle":
            vx, vy = motion.unicycle_velocity(np.asarray(self.x))
            return [self.x[0], self.x[1], vx, vy]
        return list(self.x)


@dataclass(frozen=True)
class StepResult:
    """What one frame did to the filter."""

    x: np.ndarray  # [4] posterior position and velocity [x, y, vx, vy]
    P: np.ndarray  # posterior covariance of the model's state ([:2, :2] is the position's)
    accepted: bool  # the fix corrected the state (False also when the frame had no fix)
    reinitialised: bool  # the filter was (re)started at this frame
    mahalanobis2: float | None  # squared Mahalanobis distance of the fix's innovation
    heading: float | None = None  # rad, unicycle model only


def transition(dt: float) -> np.ndarray:
    """Constant-velocity ``F(dt)`` for the state order ``[x, y, vx, vy]``."""
    return motion.cv_transition(dt)


def process_noise(dt: float, variance: float) -> np.ndarray:
    """White-noise acceleration ``Q(dt)`` in the state order ``[x, y, vx, vy]``."""
    return motion.cv_process_noise(dt, variance)


@dataclass
class TrackFilter:
    """The session's filter: timestamps, motion model, gate, re-localisation and area.

    ``R`` is the default covariance of a fix in m^2 (the bundle's validation error covariance);
    :meth:`step` may pass a per-fix one (the bundle's own uncertainty output). ``paper`` mode
    ignores both and uses the paper's ``40 I`` mm^2, and ignores odometry and the area.
    """

    config: KalmanConfig
    R: np.ndarray
    state: FilterState = field(default_factory=FilterState)
    area: Area | None = None
    tuning: FilterTuning = field(default_factory=FilterTuning)
    #: This frame's interacting models (states, covariances, predicted probabilities).
    _bank: tuple[np.ndarray, np.ndarray, np.ndarray] | None = field(
        default=None, init=False, repr=False
    )

    def __post_init__(self) -> None:
        self.R = PAPER_R if self.paper else np.asarray(self.R, dtype=float)
        if self.paper:
            self.area = None  # the paper's filter knew no area

    @property
    def paper(self) -> bool:
        return self.config.mode == "paper"

    # --- (re)initialisation -------------------------------------------------------------

    def set_pose(
        self, pose: list[float] | None, t: float | None = None, heading: float | None = None
    ) -> None:
        """Re-initialise (robot_localization's set_pose): at ``pose`` ([x, y] or
        [x, y, vx, vy], with an optional ``heading`` in rad) at time ``t`` (default: the last
        frame's), or at the next fix when ``pose`` is None."""
        self.state = FilterState(t=self.state.t if t is None else t)
        if pose is not None:
            self._initialise(np.asarray(pose, dtype=float), exact=True, heading=heading)

    def _initialise(
        self,
        pose: np.ndarray,
        exact: bool = False,
        heading: float | None = None,
        position_cov: np.ndarray | None = None,
        model: MotionModel = "constant_velocity",
    ) -> None:
        x = np.zeros(4)
        x[: pose.size] = pose
        if self.area is not None:
            x[0], x[1] = self.area.project(float(x[0]), float(x[1]))
        if self.paper:
            P = PAPER_P0.copy()
        else:
            # A given pose is taken as (almost) exact, a measured one as uncertain as R; the
            # velocity is known only when the pose states it.
            P = np.zeros((4, 4))
            cov = self.R if position_cov is None else position_cov
            P[:2, :2] = 1e-6 * np.eye(2) if exact else cov
            speed_var = 1e-6 if pose.size == 4 else self.config.initial_speed_std**2
            P[2:, 2:] = speed_var * np.eye(2)
        self.state.model = "constant_velocity"
        self.state.rejections = 0
        self.state.recent_fixes = []
        self.state.mode_x, self.state.mode_P, self.state.mode_mu = [], [], []
        if not self.paper and (model == "unicycle" or heading is not None):
            known = heading is not None or pose.size == 4
            xu, Pu = motion.unicycle_from_cv(
                x, P, heading, 1e-4 if known else self.tuning.unknown_heading_var
            )
            self._store(xu, Pu, "unicycle")
        else:
            self._store(x, P, "constant_velocity")
            if not self.paper:
                self.state.mode_x = [x.tolist(), x.tolist()]
                self.state.mode_P = [P.tolist(), P.tolist()]
                self.state.mode_mu = [0.5, 0.5]

    def _store(self, x: np.ndarray, P: np.ndarray, model: MotionModel) -> None:
        self.state.x = [float(v) for v in x]
        self.state.P = P.tolist()
        self.state.model = model

    # --- one frame ----------------------------------------------------------------------

    def step(
        self,
        z: np.ndarray | None,
        t: float,
        odometry: Odometry | None = None,
        R: np.ndarray | None = None,
    ) -> StepResult:
        """Predict to ``t``, apply the odometry, then (unless gated out) the fix ``z``.

        ``z`` None is an odometry-only update; ``R`` (m^2) overrides the session's fix
        covariance for this frame.
        """
        last = self.state.t
        check_order(last, t)
        zv = None if z is None else np.asarray(z, dtype=float).reshape(2)
        Rz = self.R if R is None or self.paper else np.asarray(R, dtype=float)
        dt = 0.0 if last is None else t - last
        if not self.state.initialised or dt > self.config.max_gap_s:
            if zv is None:
                raise NotInitialisedError(
                    "no position yet: send a CSI frame or reset the session with a pose"
                )
            self.state.t = t
            self._initialise(zv, position_cov=Rz)
            r = [float(Rz[0, 0]), float(Rz[0, 1]), float(Rz[1, 1])]
            start = [float(zv[0]), float(zv[1]), t, 0.0, 0.0, *r, _CHI2_MEDIAN, 0.0]
            self.state.recent_fixes = [start]
            return self._result(accepted=True, reinitialised=True, d2=None)
        self.state.t = t
        x, P = np.asarray(self.state.x, dtype=float), np.asarray(self.state.P, dtype=float)
        x, P = self._predict(x, P, last, t)
        if self._bank is not None and (zv is None or odometry is not None):
            x, P = motion.imm_combine(*self._bank)  # the whole prediction is needed
        if odometry is not None and not self.paper:
            x, P = self._apply_odometry(x, P, odometry)
            if self.state.model == "unicycle":
                self._bank = None
        if zv is None:
            return self._finish(x, P, accepted=False, reinitialised=False, d2=None)
        if self.paper:
            x, P, d2, _ = motion.update(x, P, motion.POSITION, zv, Rz)
            return self._finish(x, P, accepted=True, reinitialised=False, d2=d2)
        # The bundle's uncertainty is calibrated on clean CSI; on noisy CSI the fixes err
        # several times their stated sigma. How much, the fixes tell while the track held
        # (before the current run of rejections, so that a kidnapping's fixes do not count).
        kept = self.state.recent_fixes
        held = kept[: len(kept) - min(self.state.rejections, len(kept) - 1)]
        k = _misfit(held) if held else 1.0
        d2 = motion.mahalanobis2(x, P, zv, Rz)  # kept unscaled: the misfit's evidence
        accepted = motion.mahalanobis2(x, P, zv, k * Rz) <= self.config.gate_chi2
        Ru = max(self.tuning.fix_covariance_scale, k) * Rz
        window = max(_KEPT_FIXES, 2 * self.config.reinit_after)
        fix = [float(zv[0]), float(zv[1]), t, float(zv[0] - x[0]), float(zv[1] - x[1])]
        spread = float(P[0, 0] + P[1, 1]) / float(Rz[0, 0] + Rz[1, 1])
        fix += [float(Rz[0, 0]), float(Rz[0, 1]), float(Rz[1, 1]), d2, spread]
        self.state.recent_fixes = [*kept, fix][-window:]
        self.state.rejections = 0 if accepted else self.state.rejections + 1
        if self._kidnapped(P, k):
            self._relocalise(x, P)
            return self._result(accepted=True, reinitialised=True, d2=d2)
        if accepted and self._bank is not None:
            x, P = self._imm_update(zv, Ru)
        elif accepted:
            x, P, _, _ = motion.update(x, P, motion.POSITION, zv, Ru)
        elif self._bank is not None:
            x, P = motion.imm_combine(*self._bank)
        return self._finish(x, P, accepted=accepted, reinitialised=False, d2=d2)

    def _predict(
        self, x: np.ndarray, P: np.ndarray, last: float | None, t: float
    ) -> tuple[np.ndarray, np.ndarray]:
        if self.paper:
            steps = 0 if last is None else _simulator_steps(last, t)
            F = motion.cv_transition(paper.KALMAN_DT_S)
            for _ in range(steps):
                x, P = F @ x, F @ P @ F.T + PAPER_Q
            return x, P
        dt = 0.0 if last is None else t - last
        if dt <= 0.0:
            return x, P
        if self.state.model == "unicycle":
            # sub-steps keep the linearisation of a turn accurate over long gaps
            n = max(1, math.ceil(dt / _UNICYCLE_MAX_STEP_S))
            for _ in range(n):
                x, P = motion.unicycle_predict(
                    x, P, dt / n, self.tuning.accel_var, self.tuning.alpha_var
                )
            return x, P
        if self.state.mode_x:
            return self._imm_predict(dt)
        return motion.cv_predict(x, P, dt, motion.cv_process_noise(dt, self.config.process_noise))

    def _imm_predict(self, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """Mix the two models, predict each with its own process noise; the combination."""
        X = np.asarray(self.state.mode_x, dtype=float)
        Ps = np.asarray(self.state.mode_P, dtype=float)
        switch = 0.5 * (1 - math.exp(-2 * dt / self.tuning.mode_dwell_s))
        X, Ps, c = motion.imm_mix(X, Ps, np.asarray(self.state.mode_mu), switch)
        q = np.array([self.tuning.cruise_accel_var, self.config.process_noise])
        Qs = motion.cv_process_noise(dt, 1.0)[None] * q[:, None, None]
        X, Ps = motion.cv_predict_models(X, Ps, dt, Qs)
        self._bank = (X, Ps, c)
        # The gate and the kidnapping test need the prediction's position block only; the
        # whole combination is made once, after the fix (or here again when it is rejected).
        x = c @ X
        D = X[:, :2] - x[:2]
        P = np.zeros((4, 4))
        P[:2, :2] = c[0] * Ps[0, :2, :2] + c[1] * Ps[1, :2, :2] + (D.T * c) @ D
        return x, P

    def _imm_update(self, z: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Correct each model; weigh them by how well each predicted the fix."""
        assert self._bank is not None
        X, Ps, c = self._bank
        X, Ps, like = motion.update_models(X, Ps, z, R)
        mu = c * like
        total = float(mu.sum())
        mu = mu / total if total > 0 and math.isfinite(total) else c
        self._bank = (X, Ps, mu)
        return motion.imm_combine(X, Ps, mu)

    def _apply_odometry(
        self, x: np.ndarray, P: np.ndarray, odom: Odometry
    ) -> tuple[np.ndarray, np.ndarray]:
        """The twist's update of the unicycle. A constant-velocity track becomes one only once
        its velocity gives the heading (speed beyond 3 sigma): an EKF started with an unknown
        heading spreads the position across the heading's tangent only and loses the robot."""
        if self.state.model != "unicycle":
            speed2 = float(x[2] * x[2] + x[3] * x[3])
            var = float(P[2, 2] + P[3, 3]) / 2
            if speed2 <= _HEADING_SIGMAS**2 * var:
                return x, P  # the fixes have to find the heading first
            x, P = motion.unicycle_from_cv(x, P, None, var / speed2)
            self.state.model = "unicycle"
            self.state.mode_x, self.state.mode_P, self.state.mode_mu = [], [], []
        z = np.array([odom.v, odom.omega])
        x, P, _, _ = motion.update(x, P, motion.TWIST, z, np.diag([odom.v_var, odom.omega_var]))
        return x, P

    def _kidnapped(self, P: np.ndarray, k: float) -> bool:
        """The newest ``reinit_after`` fixes reject the track as a group, agree with each
        other, and jumped away from the fixes before them.

        Each fix is kept with its innovation (fix minus the predicted position, so the track
        accounts for the motion between fixes) and its own covariance (the bundle's per-frame
        uncertainty). The group is judged by its information-weighted mean innovation; it
        agrees when every pair of its innovations is within the pair's covariance. A model
        that errs the same way all along (a bias) did not jump; a run of outliers whose
        innovations scatter beyond their own covariances does not agree.
        """
        m = self.config.reinit_after
        fixes = self.state.recent_fixes
        if len(fixes) <= m or self.state.rejections < m:
            return False
        # Compared with the fixes before the run of rejections (while the track held), when
        # the kept ones reach back that far.
        run = min(self.state.rejections, len(fixes) - 1)
        new, before = fixes[-m:], fixes[: -max(m, run)]
        gate = self.tuning.kidnap_chi2
        for i in range(m):
            for j in range(i + 1, m):
                a, b = new[i], new[j]
                pair = (k * (a[5] + b[5]), k * (a[6] + b[6]), k * (a[7] + b[7]))
                if motion.quadratic_sym(b[3] - a[3], b[4] - a[4], pair) > gate:
                    return False
        # Their errors are correlated (the model errs alike at nearby places): the mean of a
        # group is taken as uncertain as one of its fixes, not m times less.
        (cx, cy), cov = motion.fuse(new)
        km = k * m
        cov = (km * cov[0], km * cov[1], km * cov[2])
        track = (cov[0] + float(P[0, 0]), cov[1] + float(P[0, 1]), cov[2] + float(P[1, 1]))
        if motion.quadratic_sym(cx, cy, track) <= gate:
            return False
        (bx, by), bcov = motion.fuse(before)
        kb = k * len(before)
        jump = (cov[0] + kb * bcov[0], cov[1] + kb * bcov[1], cov[2] + kb * bcov[2])
        return motion.quadratic_sym(cx - bx, cy - by, jump) > gate

    def _relocalise(self, x: np.ndarray, P: np.ndarray) -> None:
        """Restart where the newest fixes put the robot: the predicted position moved by their
        weighted mean innovation (the kidnapped robot's new place), as uncertain as one fix
        (their errors are correlated).

        The heading went with the pose: the constant-velocity track follows the fixes until
        its velocity gives the heading back, and the odometry's twist then drives it again."""
        m = self.config.reinit_after
        recent = self.state.recent_fixes[-m:]
        (cx, cy), (a, b, c) = motion.fuse(recent)
        position = x[:2] + np.array([cx, cy])
        self._bank = None
        self._initialise(position, position_cov=m * np.array([[a, b], [b, c]]))
        # the new track explains them
        self.state.recent_fixes = [
            [
                *f[:3],
                f[3] - cx,
                f[4] - cy,
                *f[5:8],
                motion.quadratic_sym(f[3] - cx, f[4] - cy, (f[5], f[6], f[7])),
                0.0,  # judged against their own covariance alone
            ]
            for f in recent
        ]

    def _finish(
        self,
        x: np.ndarray,
        P: np.ndarray,
        accepted: bool,
        reinitialised: bool,
        d2: float | None,
    ) -> StepResult:
        if self.area is not None:
            px, py = self.area.project(float(x[0]), float(x[1]))
            x = x.copy()
            x[0], x[1] = px, py
        if self.state.model == "unicycle":
            x[2] = motion.wrap(float(x[2]))
        self._store(x, P, self.state.model)
        if self._bank is not None:
            X, Ps, mu = self._bank
            if self.area is not None:
                for xj in X:
                    xj[0], xj[1] = self.area.project(float(xj[0]), float(xj[1]))
            self.state.mode_x, self.state.mode_P = X.tolist(), Ps.tolist()
            self.state.mode_mu = [float(m) for m in mu]
            self._bank = None
        return self._result(accepted, reinitialised, d2)

    def _result(self, accepted: bool, reinitialised: bool, d2: float | None) -> StepResult:
        pv = self.state.position_velocity()
        assert pv is not None and self.state.x is not None
        unicycle = self.state.model == "unicycle"
        return StepResult(
            x=np.asarray(pv),
            P=np.asarray(self.state.P),
            accepted=accepted,
            reinitialised=reinitialised,
            mahalanobis2=d2,
            heading=float(self.state.x[2]) if unicycle else None,
        )


#: Fixes kept for the kidnapping test and the misfit (at least ``2 * reinit_after``).
_KEPT_FIXES = 12
#: A constant-velocity track's heading is known once its speed is this many sigmas.
_HEADING_SIGMAS = 2.0
#: Median of a chi-square with 2 degrees of freedom.
_CHI2_MEDIAN = 2 * math.log(2)


def _misfit(fixes: list[list[float]]) -> float:
    """How many times its stated covariance a fix's error covariance is (at least 1).

    The bundle's uncertainty is calibrated on clean CSI; on noisy CSI its fixes err several
    times their stated sigma. Each kept fix has its squared Mahalanobis distance ``d2`` from
    the prediction (covariance ``P + R``) and the prediction's spread ``r = tr P / tr R``: if
    the errors' covariance is ``k R``, ``d2`` is about ``(r + k) / (r + 1)`` times a chi-square,
    which gives one ``k`` per fix; their median is robust to outliers.
    """
    per_fix = [(f[8] / _CHI2_MEDIAN) * (1.0 + f[9]) - f[9] for f in fixes]
    return max(1.0, statistics.median(per_fix))


#: Longest unicycle prediction step, s.
_UNICYCLE_MAX_STEP_S = 0.1


def _simulator_steps(last: float, t: float) -> int:
    """Simulator steps (0.086 s) completed between two timestamps: the paper's predictions."""
    step = paper.SIMULATOR_STEP_S
    return int(math.floor(t / step + 1e-9) - math.floor(last / step + 1e-9))
