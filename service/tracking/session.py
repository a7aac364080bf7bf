"""What frames, odometry and resets do to a robot's session record: the filter, the order rule,
the counters.

Plain functions over :class:`~service.store.records.SessionRecord` and
:class:`~service.tracking.filter.TrackFilter`, with no HTTP in them: the routes translate
requests into these calls and their exceptions into statuses. Each function mutates the record
it is given; the session store hands them a copy inside its atomic read-modify-write, so an
exception (an :class:`~service.tracking.errors.OutOfOrderError`) leaves the stored session
untouched.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import fields
from functools import lru_cache
from typing import Any

import numpy as np

from service.store.records import SessionRecord
from service.tracking.area import Area
from service.tracking.config import KalmanConfig
from service.tracking.errors import OutOfOrderError, check_order
from service.tracking.filter import TrackFilter
from service.tracking.state import Odometry, StepResult


class FrameConflict(OutOfOrderError):
    """A frame at the timestamp of the session's last frame that is not that frame: a session's
    timestamp names one frame, so it is neither a retry nor a newer frame (HTTP 409)."""


@lru_cache(maxsize=1024)
def _area(vertices: tuple[tuple[float, float], ...]) -> Area:
    """The parsed area of a stored polygon, checked when its session was created: a session's
    frames share it (parsing a polygon costs more than the frame's filter step)."""
    return Area(vertices, check=False)


def _filter(record: SessionRecord, r_m2: np.ndarray) -> TrackFilter:
    area = _area(tuple((x, y) for x, y in record.area)) if record.area else None
    return TrackFilter(record.kalman, r_m2, record.filter, area=area)


def new_session(
    model_id: str,
    r_m2: np.ndarray,
    owner: str | None = None,
    kalman: KalmanConfig | None = None,
    kalman_enabled: bool = True,
    pose: list[float] | None = None,
    heading: float | None = None,
    area: Area | None = None,
) -> SessionRecord:
    """A fresh session, started at ``pose`` ([x, y] or [x, y, vx, vy], with an optional
    ``heading``) when one is given, its filtered positions kept inside ``area``."""
    record = SessionRecord(
        model_id=model_id,
        owner=owner,
        kalman_enabled=kalman_enabled,
        kalman=kalman or KalmanConfig(),
        area=[list(v) for v in area.vertices] if area is not None else None,
    )
    if pose is not None:
        reset(record, r_m2, pose, heading)
    return record


def reset(
    record: SessionRecord,
    r_m2: np.ndarray,
    pose: list[float] | None,
    heading: float | None = None,
) -> SessionRecord:
    """Re-initialise the filter at ``pose`` (and ``heading``) now, or at the next frame."""
    f = _filter(record, r_m2)
    f.set_pose(pose, heading=heading)
    record.filter = f.state
    # nothing to replay across a reset
    record.last_step = record.last_frame_t = record.last_frame_digest = None
    return record


def _advance_clock(record: SessionRecord, t: float) -> None:
    """A session without a filter keeps only its clock (and the order rule)."""
    check_order(record.filter.t, t)
    record.filter.t = t


def apply_frames(
    record: SessionRecord,
    r_m2: np.ndarray,
    times: Sequence[float],
    positions_m: np.ndarray,
    odometry: Sequence[Odometry | None] | None = None,
    covariances_m2: Sequence[np.ndarray | None] | None = None,
    digests: Sequence[str | None] | None = None,
) -> list[StepResult | None]:
    """Run measured positions [N, 2] (m) at ``times`` (s, in order) through the session, each
    with the robot's odometry and the fix's own covariance when given.

    With the filter on, every frame is a filter step; with it off, the frames only advance the
    session's clock (``None`` results). Either way a frame older than the session's last one
    raises :class:`~service.tracking.errors.OutOfOrderError`. A frame at exactly the last frame's
    timestamp with the same ``digests`` entry (of its features and odometry) is that frame sent
    again (a retry after a lost answer): it gets the stored answer, and nothing changes; with
    another digest it raises :class:`FrameConflict`.
    """
    digest = list(digests) if digests is not None else [None] * len(times)
    replays: list[StepResult | None] = []
    while len(replays) < len(times) and _is_replay(
        record, times[len(replays)], digest[len(replays)]
    ):
        replays.append(_step_from_json(record.last_step))
    k = len(replays)
    if k == len(times):
        return replays
    times, positions_m = times[k:], positions_m[k:]
    n = len(times)
    odo = odometry[k:] if odometry is not None else [None] * n
    cov = covariances_m2[k:] if covariances_m2 is not None else [None] * n
    if record.kalman_enabled:
        f = _filter(record, r_m2)
        steps: list[StepResult | None] = [
            f.step(z, t, o, R) for t, z, o, R in zip(times, positions_m, odo, cov, strict=True)
        ]
        record.filter = f.state
        final = steps[-1]
        record.last_step = None if final is None else _step_to_json(final)
    else:
        for t in times:
            _advance_clock(record, t)
        steps = [None] * n
    record.frames += n
    record.accepted += sum(1 for s in steps if s is not None and s.accepted)
    record.rejected += sum(1 for s in steps if s is not None and not s.accepted)
    record.last_frame_t = times[-1]
    record.last_frame_digest = digest[-1]
    return replays + steps


def _is_replay(record: SessionRecord, t: float, digest: str | None) -> bool:
    """The last CSI frame again (odometry-only updates in between do not count as frames).

    A frame without a digest, or a session stored without one, is compared by its timestamp
    alone (what sessions stored by an older service remember)."""
    if record.last_frame_t is None or t != record.last_frame_t:
        return False
    stored = record.last_frame_digest
    if digest is not None and stored is not None and digest != stored:
        raise FrameConflict(
            f"a different frame with timestamp {t} s was already applied to this session; "
            "a frame sent again must be the same (features and odometry), a new one needs a "
            "later timestamp"
        )
    return record.last_step is not None or not record.kalman_enabled


def _step_to_json(step: StepResult) -> dict[str, Any]:
    """Plain JSON values (arrays to lists, numpy scalars to Python's), for any store."""
    return {
        f.name: v.tolist() if isinstance(v := getattr(step, f.name), np.ndarray | np.generic) else v
        for f in fields(step)
    }


def _step_from_json(stored: dict[str, Any] | None) -> StepResult | None:
    if stored is None:  # the filter is off: a replay has no step either
        return None
    values: dict[str, Any] = {
        k: np.asarray(v) if isinstance(v, list) else v for k, v in stored.items()
    }
    return StepResult(**{**values, "replayed": True})


def apply_odometry(
    record: SessionRecord, r_m2: np.ndarray, t: float, odometry: Odometry
) -> StepResult | None:
    """An odometry-only update at ``t`` (between CSI frames); None for a session without a
    filter (only its clock advances). A filter with no position yet raises
    :class:`~service.tracking.errors.NotInitialisedError`."""
    if not record.kalman_enabled:
        _advance_clock(record, t)
        return None
    f = _filter(record, r_m2)
    step = f.step(None, t, odometry)
    record.filter = f.state
    return step
