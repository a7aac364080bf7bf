"""Re-localisation: the kidnapping test on the newest fixes, where the filter restarts, and the
track it left.

Rejected fixes are kept, and the filter re-localises at them only when a group of them agree
with each other and jumped away from the fixes before (a kidnapped robot: the fixes are
consistent, the track is not), never after a run of scattered outliers. A track that
re-localised keeps the track it left (:class:`~service.tracking.state.LeftTrack`), dead-reckoned
on the odometry or predicted at constant velocity, for a few fixes, and goes back to it when they
favour it: two noisy fixes that err alike, or a fix made while a body blocked the line of sight,
can pass for a kidnapping.
"""

from __future__ import annotations

from service.tracking import motion, unicycle
from service.tracking.config import FilterTuning
from service.tracking.fixes import CHI2_MEDIAN, fix_log_likelihood, scaled
from service.tracking.motion import Mat, Vec
from service.tracking.state import LeftTrack, Odometry


def kidnapped(
    fixes: list[list[float]],
    count: int,
    P: Mat,
    k: float,
    m: int,
    run: int,
    own: motion.Sym2,
    gate: float,
) -> bool:
    """The newest ``m`` of the kept ``fixes`` reject the track as a group, agree with each
    other, and jumped away from the fixes before the newest ``run`` (at least ``m``); ``count``
    fixes since the track started.

    Each fix is kept with its innovation (fix minus the predicted position, so the track
    accounts for the motion between fixes), its own covariance (the bundle's per-frame
    uncertainty), scaled by the fixes' misfit ``k``. The group is judged by its
    information-weighted mean innovation; it agrees when every pair of its innovations is
    within the pair's covariance (chi-square ``gate``). A model that errs the same way all
    along (a bias) did not jump; a run of outliers whose innovations scatter beyond their
    covariances does not agree. ``own`` is the model's own error covariance (the session's
    ``R``, :func:`group_mean`).
    """
    if len(fixes) <= m or count < 3 * m:
        return False  # (a track just started is too short to have jumped from)
    new, before = fixes[-m:], fixes[: -max(m, run)]
    for i in range(m):
        for j in range(i + 1, m):
            a, b = new[i], new[j]
            pair = (k * (a[2] + b[2]), k * (a[3] + b[3]), k * (a[4] + b[4]))
            if motion.quadratic_sym(b[0] - a[0], b[1] - a[1], pair) > gate:
                return False
    (cx, cy), cov = group_mean(new, k, own)
    track = (cov[0] + P[0][0], cov[1] + P[0][1], cov[2] + P[1][1])
    if motion.quadratic_sym(cx, cy, track) <= gate:
        return False
    (bx, by), bcov = group_mean(before, k, own)
    jump = (cov[0] + bcov[0], cov[1] + bcov[1], cov[2] + bcov[2])
    return motion.quadratic_sym(cx - bx, cy - by, jump) > gate


def group_mean(
    fixes: list[list[float]], k: float, own: motion.Sym2
) -> tuple[tuple[float, float], motion.Sym2]:
    """The weighted mean innovation of some fixes, and its covariance.

    A fix's error is the model's own (``own``: the session's ``R``, measured on clean
    validation rows), which nearby fixes share (the model errs alike at nearby places), plus
    the frame's noise, independent from frame to frame: their mean is as uncertain as the
    model's error plus the noise averaged over the group."""
    mean, cov = motion.fuse(fixes)
    return mean, (k * cov[0] + own[0], k * cov[1] + own[1], k * cov[2] + own[2])


def relocalisation(
    x: Vec, recent: list[list[float]], k: float, fix_scale: float
) -> tuple[Vec, motion.Sym2, list[list[float]]]:
    """Where the ``recent`` fixes put the robot, with its covariance, and those fixes as the new
    track keeps them.

    The place is the predicted position ``x`` moved by their weighted mean innovation (the
    kidnapped robot's new place), weighed as one fix (their errors are correlated) that errs
    ``k`` times its stated covariance (the fixes' misfit), at least ``fix_scale``: as the update
    weighs each of the fixes that follow. The new track explains the fixes, judged against
    their own covariance alone."""
    (cx, cy), cov = motion.fuse(recent)
    pose = [x[0] + cx, x[1] + cy]
    position_cov = scaled(len(recent) * max(fix_scale, k), cov)
    kept = []
    for f in recent:
        y0, y1, own = f[0] - cx, f[1] - cy, (f[2], f[3], f[4])
        kept.append([y0, y1, *own, motion.quadratic_sym(y0, y1, own) / CHI2_MEDIAN])
    return pose, position_cov, kept


def left_track_scale(left: LeftTrack, tuning: FilterTuning) -> float:
    """The multiple of a fix's covariance the left track is judged with: its update's."""
    if len(left.x) > 4:
        return tuning.odometry_fix_covariance_scale
    return tuning.fix_covariance_scale


def follow_left_track(
    left: LeftTrack,
    dt: float,
    odometry: Odometry | None,
    tuning: FilterTuning,
    process_noise: float,
) -> None:
    """Carry the track a re-localisation left to the frame's time: a unicycle dead-reckoned
    on the same odometry, a constant-velocity track predicted with ``process_noise``."""
    if len(left.x) == 4:
        if dt > 0.0:
            left.x, left.P = motion.cv_predict(left.x, left.P, dt, process_noise)
        return
    x, P = unicycle.predict(left.x, left.P, dt, tuning) if dt > 0.0 else (left.x, left.P)
    if odometry is not None:
        z, R = unicycle.twist(odometry, tuning)
        x, P, _, _ = motion.update(x, P, motion.TWIST, z, R)
    left.x, left.P = x, P


def weigh_left_track(
    left: LeftTrack, x: Vec, P: Mat, z: tuple[float, float], R: motion.Sym2
) -> None:
    """Add a fix's evidence for the left track against the current one ``x, P`` (the
    log-likelihood ratio, under the covariance ``R`` the update weighs the fix with)."""
    left.llr += fix_log_likelihood(z, left.x, left.P, R) - fix_log_likelihood(z, x, P, R)
    left.fixes += 1
