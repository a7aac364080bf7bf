"""Frames and resets applied to session records: the filter's answers, the order rule, counters."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest

from service.store.memory import MemorySessionStore
from service.tracking.config import KalmanConfig
from service.tracking.errors import OutOfOrderError
from service.tracking.filter import TrackFilter
from service.tracking.session import FrameConflict, apply_frames, apply_odometry, new_session, reset
from service.tracking.state import Odometry

R = 0.01 * np.eye(2)  # m^2


def _track(n: int = 8) -> tuple[list[float], np.ndarray]:
    times = [0.2 * i for i in range(n)]
    positions = np.stack([0.1 * np.arange(n), 1.5 + 0.05 * np.arange(n)], axis=1)
    return times, positions


def test_frames_are_the_filters_steps_and_counted() -> None:
    times, z = _track()
    z[5] += [3.0, 3.0]  # one wild estimate: gated out (the single-fix rule off: 42 sigma)
    config = KalmanConfig(process_noise=0.05, jump_chi2=1e12)
    record = new_session("m", R, kalman=config)
    steps = apply_frames(record, R, times[:4], z[:4])
    steps += apply_frames(record, R, times[4:], z[4:])  # resumes from the stored state
    reference = TrackFilter(config, R)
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


def test_a_frame_sent_again_gets_the_stored_answer_and_changes_nothing() -> None:
    times, z = _track(4)
    record = new_session("m", R)
    first = apply_frames(record, R, times, z)
    before = record.model_copy(deep=True)
    again = apply_frames(record, R, times[-1:], z[-1:] + 0.5)  # a retry of the last frame
    assert again[0] is not None and first[-1] is not None
    assert np.array_equal(again[0].x, first[-1].x) and np.array_equal(again[0].P, first[-1].P)
    assert again[0].accepted == first[-1].accepted
    assert again[0].replayed and not first[-1].replayed  # the metrics count it once
    assert record == before  # no second filter step, no count
    # A batch that starts with the retried frame replays it and filters the rest.
    more = apply_frames(record, R, [times[-1], times[-1] + 0.2], np.vstack([z[-1], z[-1]]))
    assert more[0] is not None and np.array_equal(more[0].x, first[-1].x)
    assert more[0].replayed and more[1] is not None and not more[1].replayed
    assert record.frames == 5
    with pytest.raises(OutOfOrderError):  # an older frame is still refused
        apply_frames(record, R, times[:1], z[:1])


def test_without_a_filter_a_frame_sent_again_is_not_counted_twice() -> None:
    times, z = _track(3)
    record = new_session("m", R, kalman_enabled=False)
    apply_frames(record, R, times, z)
    assert apply_frames(record, R, times[-1:], z[-1:]) == [None]
    assert record.frames == 3


def test_nothing_is_replayed_across_a_reset() -> None:
    times, z = _track(3)
    record = new_session("m", R)
    apply_frames(record, R, times, z)
    reset(record, R, None)
    steps = apply_frames(record, R, times[-1:], z[-1:])
    assert steps[0] is not None and steps[0].reinitialised and record.frames == 4


def test_the_stored_answer_is_plain_json_for_any_store() -> None:
    times, z = _track(3)
    record = new_session("m", R)
    apply_frames(record, R, times, z)
    again = type(record).model_validate_json(record.model_dump_json())  # as Redis stores it
    assert again == record
    replay = apply_frames(again, R, times[-1:], z[-1:])[0]
    assert replay is not None and isinstance(replay.x, np.ndarray) and replay.x.shape == (4,)


def test_a_frame_at_an_odometry_updates_time_is_a_new_frame_not_a_replay() -> None:
    times, z = _track(3)
    record = new_session("m", R)
    apply_frames(record, R, times, z)
    t = times[-1] + 0.1
    apply_odometry(record, R, t, Odometry(v=0.5, omega=0.0, v_var=1e-4, omega_var=1e-4))
    step = apply_frames(record, R, [t], z[-1:] + [0.05, 0.0])[0]
    assert step is not None and record.frames == 4
    again = apply_frames(record, R, [t], z[-1:])[0]  # that frame sent again: its stored answer
    assert again is not None and np.array_equal(again.x, step.x) and record.frames == 4


def test_a_session_stored_by_the_previous_filter_layout_loads_and_keeps_filtering() -> None:
    """Sessions in Redis outlive an upgrade: the IMM's mode fields and kept fixes of the older
    five-number layout are ignored, the track itself carries on."""
    import orjson

    from service.store.records import SessionRecord

    times, z = _track()
    record = new_session("m", R)
    apply_frames(record, R, times[:4], z[:4])
    stored = orjson.loads(record.model_dump_json())
    stored["filter"]["mode_x"] = [[0.0] * 4, [0.0] * 4]
    stored["filter"]["mode_P"] = [np.eye(4).tolist(), np.eye(4).tolist()]
    stored["filter"]["mode_mu"] = [0.5, 0.5]
    stored["filter"]["recent_fixes"] = [[0.1, 1.6, 0.6, 0.0, 0.0]]  # (x, y, t, ., .) of old
    old = SessionRecord.model_validate_json(orjson.dumps(stored))
    assert old.filter.x == record.filter.x and old.frames == 4
    steps = apply_frames(old, R, times[4:], z[4:])
    assert all(s is not None and s.accepted for s in steps)
    assert old.frames == 8
    assert all(len(f) != 5 for f in old.filter.recent_fixes)


def test_a_frame_is_its_timestamp_and_digest_another_at_that_time_is_a_conflict() -> None:
    times, z = _track(3)
    record = new_session("m", R)
    digests = ["a", "b", "c"]
    first = apply_frames(record, R, times, z, digests=digests)
    before = record.model_copy(deep=True)
    again = apply_frames(record, R, times[-1:], z[-1:], digests=["c"])[0]  # a retry
    assert again is not None and first[-1] is not None
    assert np.array_equal(again.x, first[-1].x) and record == before
    with pytest.raises(FrameConflict, match="a different frame with timestamp 0.4 s"):
        apply_frames(record, R, times[-1:], z[-1:] + 0.5, digests=["other"])
    with pytest.raises(FrameConflict):  # ...also at the head of a batch
        apply_frames(record, R, [times[-1], 1.0], z[:2], digests=["other", "d"])
    assert record == before
    assert isinstance(FrameConflict("x"), OutOfOrderError)  # the routes' 409
    apply_frames(record, R, [times[-1], 1.0], z[:2], digests=["c", "d"])  # replay, then new
    assert record.frames == 4 and record.last_frame_digest == "d"
    reset(record, R, None)
    assert record.last_frame_digest is None


def test_a_sessions_area_is_parsed_once_not_per_frame(monkeypatch: pytest.MonkeyPatch) -> None:
    from service.tracking import session
    from service.tracking.area import Area

    built = []
    check = Area.__post_init__

    def counted(self: Area, check_simple: bool) -> None:
        built.append(self.vertices)
        check(self, check_simple)

    session._area.cache_clear()
    monkeypatch.setattr(Area, "__post_init__", counted)
    record = new_session("m", R, area=Area.box(-1.0, 0.0, 1.0, 3.0))
    built.clear()
    times, z = _track(6)
    for i in range(6):
        apply_frames(record, R, times[i : i + 1], z[i : i + 1] + [5.0, 0.0])  # outside
    assert len(built) == 1
    assert record.filter.x is not None and record.filter.x[0] <= 1.0
