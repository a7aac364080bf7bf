"""What frames and resets do to a robot's session record: the filter, the order rule, the counters.

Plain functions over :class:`~service.sessions.SessionRecord` and :mod:`service.kalman`, with no
HTTP in them: the routes translate requests into these calls and their exceptions into statuses.
Each function mutates the record it is given; the session store hands them a copy inside its
atomic read-modify-write, so an exception (an :class:`~service.kalman.OutOfOrderError`) leaves
the stored session untouched.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from service.kalman import KalmanConfig, OutOfOrderError, StepResult, TrackFilter
from service.sessions import SessionRecord


def new_session(
    model_id: str,
    r_m2: np.ndarray,
    owner: str | None = None,
    kalman: KalmanConfig | None = None,
    kalman_enabled: bool = True,
    pose: list[float] | None = None,
) -> SessionRecord:
    """A fresh session, started at ``pose`` ([x, y] or [x, y, vx, vy]) when one is given."""
    record = SessionRecord(
        model_id=model_id,
        owner=owner,
        kalman_enabled=kalman_enabled,
        kalman=kalman or KalmanConfig(),
    )
    if pose is not None:
        reset(record, r_m2, pose)
    return record


def reset(record: SessionRecord, r_m2: np.ndarray, pose: list[float] | None) -> SessionRecord:
    """Re-initialise the filter at ``pose`` now, or at the next frame (``None``)."""
    f = TrackFilter(record.kalman, r_m2, record.filter)
    f.set_pose(pose)
    record.filter = f.state
    return record


def apply_frames(
    record: SessionRecord, r_m2: np.ndarray, times: Sequence[float], positions_m: np.ndarray
) -> list[StepResult | None]:
    """Run measured positions [N, 2] (m) at ``times`` (s, in order) through the session.

    With the filter on, every frame is a filter step; with it off, the frames only advance the
    session's clock (``None`` results). Either way a frame older than the session's last one
    raises :class:`OutOfOrderError`.
    """
    if record.kalman_enabled:
        f = TrackFilter(record.kalman, r_m2, record.filter)
        steps: list[StepResult | None] = [
            f.step(z, t) for t, z in zip(times, positions_m, strict=True)
        ]
        record.filter = f.state
    else:
        for t in times:
            last = record.filter.t
            if last is not None and t < last:
                raise OutOfOrderError(f"frame timestamp {t} s is older than the last one, {last} s")
            record.filter.t = t
        steps = [None] * len(times)
    record.frames += len(times)
    record.accepted += sum(1 for s in steps if s is not None and s.accepted)
    record.rejected += sum(1 for s in steps if s is not None and not s.accepted)
    return steps
