"""Frames and resets applied to session records: the filter's answers, the order rule, counters."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest

from service.kalman import KalmanConfig, OutOfOrderError, TrackFilter
from service.sessions import MemorySessionStore
from service.tracking import apply_frames, new_session, reset

R = 0.01 * np.eye(2)  # m^2


def _track(n: int = 8) -> tuple[list[float], np.ndarray]:
    times = [0.2 * i for i in range(n)]
    positions = np.stack([0.1 * np.arange(n), 1.5 + 0.05 * np.arange(n)], axis=1)
    return times, positions


def test_frames_are_the_filters_steps_and_counted() -> None:
    times, z = _track()
    z[5] += [3.0, 3.0]  # one wild estimate: gated out
    record = new_session("m", R, kalman=KalmanConfig(process_noise=0.05))
    steps = apply_frames(record, R, times[:4], z[:4])
    steps += apply_frames(record, R, times[4:], z[4:])  # resumes from the stored state
    reference = TrackFilter(KalmanConfig(process_noise=0.05), R)
    for step, t, zi in zip(steps, times, z, strict=True):
        expected = reference.step(zi, t)
        assert step is not None and np.array_equal(step.x, expected.x)
        assert step.accepted == expected.accepted
    assert [s.accepted for s in steps if s is not None].count(False) == 1
    assert (record.frames, record.accepted, record.rejected) == (8, 7, 1)
    assert record.filter == reference.state


def test_without_a_filter_frames_only_advance_the_clock_in_order() -> None:
    times, z = _track(3)
    record = new_session("m", R, kalman_enabled=False)
    assert apply_frames(record, R, times, z) == [None, None, None]
    assert record.filter.t == times[-1] and not record.filter.initialised
    assert (record.frames, record.accepted, record.rejected) == (3, 0, 0)
    with pytest.raises(OutOfOrderError, match="older"):
        apply_frames(record, R, [times[0]], z[:1])
    apply_frames(record, R, [times[-1]], z[:1])  # the same time again is not older


@pytest.mark.parametrize("enabled", [True, False])
def test_an_old_frame_changes_nothing_in_the_store(enabled: bool) -> None:
    async def go() -> None:
        times, z = _track(4)
        store = MemorySessionStore()
        record = new_session("m", R, kalman_enabled=enabled)
        await store.create(record)
        await store.update(record.session_id, lambda rec: apply_frames(rec, R, times, z))
        before = await store.get(record.session_id)
        with pytest.raises(OutOfOrderError):
            await store.update(
                record.session_id, lambda rec: apply_frames(rec, R, [0.5, 0.1], z[:2])
            )
        assert await store.get(record.session_id) == before

    asyncio.run(go())


def test_new_session_and_reset_start_at_a_pose_or_at_the_next_frame() -> None:
    assert not new_session("m", R).filter.initialised
    record = new_session("m", R, pose=[1.0, 2.0, 0.5, 0.0])
    assert record.filter.x == [1.0, 2.0, 0.5, 0.0]
    times, z = _track(2)
    apply_frames(record, R, times, z)
    assert reset(record, R, [3.0, 4.0]) is record
    assert record.filter.x is not None and record.filter.x[:2] == [3.0, 4.0]
    reset(record, R, None)
    assert not record.filter.initialised and record.filter.t == times[-1]  # the clock stays
    step = apply_frames(record, R, [1.0], np.array([[5.0, 5.0]]))[0]
    assert step is not None and step.reinitialised and np.allclose(step.x[:2], [5.0, 5.0])
