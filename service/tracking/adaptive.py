"""The ``adaptive`` mode: the tuned filter whose fix weighting and process noise come from the
session's own innovations instead of hand-picked constants.

Everything else (the gate, the kidnapping test, the heading bank, the odometry's unicycle, the
area) is the tuned filter's (:mod:`service.tracking.filter`); this module only estimates, on
every accepted fix, the two quantities the tuned filter fixes by hand:

- **The fixes' covariance scale** ``r_scale`` (covariance matching, Sage-Husa style): an
  innovation ``y = z - x`` of a fix whose errors have covariance ``a R`` under a prediction of
  covariance ``P`` has ``E[y' R^-1 y] = tr(R^-1 P) + 2 a``; each fix's ``a`` is averaged with a
  forgetting window (:attr:`~service.tracking.config.AdaptiveTuning.r_window`), within bounds.
- **The correlation of consecutive fixes**: the model errs alike at nearby places, so fixes
  ``dt`` apart carry correlated errors, ``rho = exp(-dt / tau)`` with ``tau`` the errors'
  correlation time (:attr:`~service.tracking.config.AdaptiveTuning.correlation_s`). The update
  weighs each fix with ``(1 + rho) / (1 - rho)`` times its (scaled) covariance: the variance
  of a mean of AR(1) errors over that of independent ones, so a run of alike fixes counts as
  the fewer independent fixes it is worth; the whole error counts as correlated, not only the
  stated share of it (docs/decisions/006-adaptive-filter.md).
- **The process noise** ``q`` of the constant-velocity model: each fix's normalised innovation
  ``e = y' (P + a R)^-1 y / 2`` (1 on average while the prediction's covariance ``P`` and the
  fix's estimated one ``a R`` explain the innovations) multiplies ``q`` by
  ``1 + (e - 1) / q_window`` (:attr:`~service.tracking.config.AdaptiveTuning.q_window`): a turn
  the track lags raises it within a few fixes, a straight line lowers it, within bounds. The
  gain-based estimates (``Q = K C K'``, Mohamed and Schwarz) match innovations against the
  update's own ``S``, which the correlation multiple inflates on purpose, and shrink ``q`` to
  its floor. A unicycle track (one with odometry) keeps
  :class:`~service.tracking.config.FilterTuning`'s process noise: its twist is measured.

The estimates live in :class:`~service.tracking.state.AdaptiveState`, plain floats in the
session's :class:`~service.tracking.state.FilterState`, so both stores keep them as JSON and a
replayed frame (the stored answer) changes nothing.
"""

from __future__ import annotations

import math

from service.tracking import motion
from service.tracking.config import AdaptiveTuning, KalmanConfig
from service.tracking.motion import Mat, Vec
from service.tracking.state import AdaptiveState, FilterState


def correlation_multiple(dt: float, correlation_s: float) -> float:
    """``(1 + rho) / (1 - rho)`` for fixes ``dt`` apart whose errors' correlation time is
    ``correlation_s``: 1 for independent fixes, growing as they come closer."""
    if dt <= 0.0:
        dt = 1e-3
    rho = math.exp(-dt / correlation_s) if correlation_s > 0 else 0.0
    return (1.0 + rho) / (1.0 - rho)


def estimates(state: FilterState) -> AdaptiveState:
    """The session's estimates, created at their priors on first use."""
    if state.adaptive is None:
        state.adaptive = AdaptiveState()
    return state.adaptive


def interval(state: FilterState, tuning: AdaptiveTuning) -> float:
    """The time (s) from the previous fix to one at the state's time (before a second fix:
    the assumed one)."""
    last, t = estimates(state).last_fix_t, state.t
    return tuning.interval_s if last is None or t is None or t <= last else t - last


def fix_scale(state: FilterState, tuning: AdaptiveTuning) -> float:
    """The multiple of a fix's stated covariance that the update weighs a fix at the state's
    time with: the estimated scale of its errors times the correlation multiple of its
    interval."""
    dt = interval(state, tuning)
    return estimates(state).r_scale * correlation_multiple(dt, tuning.correlation_s)


def process_noise(state: FilterState, config: KalmanConfig) -> float:
    """The constant-velocity model's white-noise acceleration variance, (m/s^2)^2: the
    estimate in the ``adaptive`` mode (once it has one), else ``config.process_noise``."""
    q = state.adaptive.q if config.mode == "adaptive" and state.adaptive is not None else None
    return config.process_noise if q is None else q


def observe(
    state: FilterState,
    x: Vec,
    P: Mat,
    z: tuple[float, float],
    R: motion.Sym2,
    config: KalmanConfig,
    tuning: AdaptiveTuning,
) -> None:
    """Learn from an accepted fix ``z`` (stated covariance ``R``) at the state's time on the
    predicted track ``x``, ``P``: the fixes' covariance scale and, for a constant-velocity
    track, the process noise."""
    q = process_noise(state, config)  # the one the prediction used
    est = estimates(state)
    y0, y1 = z[0] - x[0], z[1] - x[1]
    n = est.fixes + 1
    if state.model == "constant_velocity" and not state.hypotheses and len(x) == 4:
        # The innovation against what the prediction and the fix's own errors explain.
        a = est.r_scale
        nis = 0.5 * motion.quadratic_sym(
            y0, y1, (P[0][0] + a * R[0], P[0][1] + a * R[1], P[1][1] + a * R[2])
        )
        step = min(max(1.0 + (nis - 1.0) / tuning.q_window, 0.5), 2.0)
        est.q = min(max(q * step, tuning.q_min), tuning.q_max)
    # The scale: E[y' R^-1 y] = tr(R^-1 P) + 2 a.
    det = R[0] * R[2] - R[1] * R[1]
    tr = (R[2] * P[0][0] - 2.0 * R[1] * P[0][1] + R[0] * P[1][1]) / det
    a = min(max(0.5 * (motion.quadratic_sym(y0, y1, R) - tr), 0.0), tuning.r_scale_max)
    lam = max(1.0 / n, 1.0 / tuning.r_window)
    scale = (1.0 - lam) * est.r_scale + lam * a
    est.r_scale = min(max(scale, tuning.r_scale_min), tuning.r_scale_max)
    est.fixes = n
    est.last_fix_t = state.t
