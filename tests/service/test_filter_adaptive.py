"""The ``adaptive`` mode on synthetic tracks with known truth: its estimate of the fixes'
covariance scale, its process noise on a turn, its stored state and retries, and its
arithmetic against filterpy."""

from __future__ import annotations

import math
import pickle

import numpy as np
import pytest
from filterpy.kalman import KalmanFilter

from service.store.records import SessionRecord
from service.tracking import adaptive, motion, session
from service.tracking.config import AdaptiveTuning, KalmanConfig
from service.tracking.filter import TrackFilter
from service.tracking.state import AdaptiveState, FilterState, StepResult

ADAPTIVE = KalmanConfig(mode="adaptive")
#: An obstacle course's pace: 4 fixes a second.
DT = 0.25
#: The synthetic fixes err independently from fix to fix: a model whose errors' correlation
#: time is far below the fix interval.
WHITE = AdaptiveTuning(correlation_s=0.01)


def straight(n: int, speed: float = 0.3) -> tuple[np.ndarray, np.ndarray]:
    t = np.arange(n) * DT
    return t, np.stack([0.5 + speed * t, 1.0 + 0.5 * speed * t], axis=1)


def run(f: TrackFilter, t: np.ndarray, z: np.ndarray) -> list[StepResult]:
    return [f.step(zi, float(ti)) for ti, zi in zip(t, z, strict=True)]


def scale_of(f: TrackFilter) -> float:
    assert f.state.adaptive is not None
    return f.state.adaptive.r_scale


@pytest.mark.parametrize(("stated_mm", "true_mm"), [(40.0, 40.0), (40.0, 160.0), (380.0, 150.0)])
def test_the_fixes_scale_converges_toward_the_truth(stated_mm: float, true_mm: float) -> None:
    """A fix covariance stated ``stated`` where the errors are ``true``: the estimate of their
    ratio approaches ``(true / stated)^2`` (within a factor 1.6, from an average of 30 fixes)
    and stays within its bounds."""
    t, truth = straight(400)
    z = truth + true_mm / 1000 * np.random.default_rng(2).standard_normal(truth.shape)
    f = TrackFilter(ADAPTIVE, (stated_mm / 1000) ** 2 * np.eye(2), adaptation=WHITE)
    f.set_pose(list(truth[0]), t=0.0)
    scales = []
    for ti, zi in zip(t[1:], z[1:], strict=True):
        f.step(zi, float(ti))
        scales.append(scale_of(f))
    expect = (true_mm / stated_mm) ** 2
    late = float(np.median(scales[200:]))
    assert expect / 1.6 < late < expect * 1.6, (late, expect)
    tuning = AdaptiveTuning()
    assert all(tuning.r_scale_min <= s <= tuning.r_scale_max for s in scales)


def test_the_scale_stays_within_its_bounds_on_absurd_statements() -> None:
    t, truth = straight(120)
    z = truth + 0.3 * np.random.default_rng(4).standard_normal(truth.shape)
    f = TrackFilter(ADAPTIVE, 1e-6 * np.eye(2))  # 1 mm stated, 300 mm real
    run(f, t, z)
    assert scale_of(f) <= AdaptiveTuning().r_scale_max
    g = TrackFilter(ADAPTIVE, 100.0 * np.eye(2))  # 10 m stated
    run(g, t, truth)
    assert scale_of(g) == AdaptiveTuning().r_scale_min


def test_the_process_noise_rises_on_a_turn_and_falls_on_a_straight_line() -> None:
    """Straight at 0.3 m/s, then a U-turn of 1 m radius, then straight again: the estimated
    white-noise acceleration during the turn exceeds the one before it, and the track lags the
    turn less than one whose process noise stays at the estimate's floor."""
    speed, radius = 0.3, 1.0
    t_turn = math.pi * radius / speed
    t = np.arange(0.0, 20.0 + t_turn + 20.0, DT)
    truth = np.empty((len(t), 2))
    for i, ti in enumerate(t):
        if ti < 20.0:
            truth[i] = (0.5 + speed * ti, 1.0)
        elif ti < 20.0 + t_turn:
            a = (ti - 20.0) * speed / radius
            truth[i] = (6.5 + radius * math.sin(a), 1.0 + radius * (1 - math.cos(a)))
        else:
            truth[i] = (6.5 - speed * (ti - 20.0 - t_turn), 1.0 + 2 * radius)
    z = truth + 0.02 * np.random.default_rng(5).standard_normal(truth.shape)
    f = TrackFilter(ADAPTIVE, 0.02**2 * np.eye(2), adaptation=WHITE)
    f.set_pose([*truth[0], speed, 0.0], t=0.0)
    q, err = [], []
    for ti, zi, xi in zip(t[1:], z[1:], truth[1:], strict=True):
        err.append(float(np.linalg.norm(f.step(zi, float(ti)).x[:2] - xi)))
        q.append(adaptive.process_noise(f.state, ADAPTIVE))
    q_arr = np.array(q)
    times = t[1:]
    before = float(np.median(q_arr[(times > 10.0) & (times < 20.0)]))
    during = float(q_arr[(times >= 20.0) & (times < 20.0 + t_turn + 1.0)].max())
    assert during > 3.0 * before, (before, during)
    tuning = AdaptiveTuning()
    assert tuning.q_min <= q_arr.min() and q_arr.max() <= tuning.q_max
    fixed = TrackFilter(KalmanConfig(process_noise=tuning.q_min), 0.02**2 * np.eye(2))
    fixed.set_pose([*truth[0], speed, 0.0], t=0.0)
    lag = [float(np.linalg.norm(fixed.step(zi, float(ti)).x[:2] - xi))
           for ti, zi, xi in zip(t[1:], z[1:], truth[1:], strict=True)]  # fmt: skip
    assert max(err) < 0.5 * max(lag), (max(err), max(lag))  # the turn followed closer


def test_the_state_round_trips_through_json_and_resumes_alike() -> None:
    t, truth = straight(60)
    z = truth + 0.05 * np.random.default_rng(6).standard_normal(truth.shape)
    R = 0.03**2 * np.eye(2)
    f = TrackFilter(ADAPTIVE, R)
    run(f, t[:30], z[:30])
    assert isinstance(f.state.adaptive, AdaptiveState) and f.state.adaptive.fixes > 20
    record = SessionRecord(model_id="m", kalman=ADAPTIVE, filter=f.state)
    back = SessionRecord.model_validate_json(record.model_dump_json())
    assert back.kalman.mode == "adaptive" and back.filter.adaptive == f.state.adaptive
    expect = run(TrackFilter(ADAPTIVE, R, pickle.loads(pickle.dumps(f.state))), t[30:], z[30:])
    for again in (back.filter, record.clone().filter):
        got = run(TrackFilter(ADAPTIVE, R, again), t[30:], z[30:])
        np.testing.assert_allclose([s.x for s in got], [s.x for s in expect], atol=1e-12)


def test_a_record_stored_before_the_mode_loads_with_no_estimates() -> None:
    state = FilterState(x=[1.0, 2.0, 0.0, 0.0], P=(0.01 * np.eye(4)).tolist(), t=0.0)
    record = SessionRecord(model_id="m", filter=state)
    raw = record.model_dump(mode="json")
    del raw["filter"]["adaptive"]
    back = SessionRecord.model_validate(raw)
    assert back.filter.adaptive is None
    step = TrackFilter(ADAPTIVE, 0.03**2 * np.eye(2), back.filter).step(np.array([1.0, 2.0]), 1.0)
    assert step.accepted and back.filter.adaptive is not None


def test_a_retried_frame_gets_the_stored_answer_and_changes_nothing() -> None:
    R = 0.03**2 * np.eye(2)
    record = session.new_session("m", R, kalman=ADAPTIVE, pose=[0.5, 1.0])
    t, truth = straight(10)
    z = truth + 0.03 * np.random.default_rng(7).standard_normal(truth.shape)
    session.apply_frames(record, R, list(t[1:6]), z[1:6], digests=["d"] * 5)
    before = pickle.dumps(record.filter)
    again = session.apply_frames(record, R, [float(t[5])], z[5:6], digests=["d"])
    assert again[0] is not None and again[0].replayed
    assert pickle.dumps(record.filter) == before


def test_the_estimates_outlive_a_reset() -> None:
    t, truth = straight(40)
    z = truth + 0.1 * np.random.default_rng(8).standard_normal(truth.shape)
    f = TrackFilter(ADAPTIVE, 0.03**2 * np.eye(2))
    run(f, t, z)
    learnt = scale_of(f)
    f.set_pose([1.0, 1.0])
    assert scale_of(f) == learnt > 3.0


def test_one_step_is_filterpys_with_the_estimated_q_and_r() -> None:
    """Predict and update of a constant-velocity track: filterpy's Kalman filter with
    ``Q(dt)`` of the estimated acceleration variance and ``R`` times the fix scale."""
    R = 0.03**2 * np.eye(2)
    t, truth = straight(20)
    z = truth + 0.03 * np.random.default_rng(9).standard_normal(truth.shape)
    f = TrackFilter(ADAPTIVE, R)
    run(f, t[:19], z[:19])
    state = pickle.loads(pickle.dumps(f.state))
    assert state.x is not None and state.P is not None
    q = adaptive.process_noise(state, ADAPTIVE)
    dt = float(t[19] - t[18])
    ref = KalmanFilter(dim_x=4, dim_z=2)
    ref.x, ref.P = np.array(state.x), np.array(state.P)
    ref.F, ref.Q = motion.cv_transition(dt), motion.cv_process_noise(dt, q)
    ref.H = np.eye(2, 4)
    ref.predict()
    state.t = float(t[19])
    k, _ = TrackFilter(ADAPTIVE, R, state)._misfit_now()
    scale = max(adaptive.fix_scale(state, AdaptiveTuning()), k)
    state.t = float(t[18])
    ref.update(z[19], R=scale * R)
    step = f.step(z[19], float(t[19]))
    assert step.accepted
    np.testing.assert_allclose(step.x, ref.x, atol=1e-12)
    np.testing.assert_allclose(step.P, ref.P, atol=1e-12)


def test_the_correlation_multiple() -> None:
    assert adaptive.correlation_multiple(1e9, 1.0) == pytest.approx(1.0)
    assert adaptive.correlation_multiple(0.25, 1.0) == pytest.approx(
        (1 + math.exp(-0.25)) / (1 - math.exp(-0.25))
    )
    assert adaptive.correlation_multiple(0.25, 0.0) == 1.0
    assert adaptive.correlation_multiple(0.1, 1.0) > adaptive.correlation_multiple(0.3, 1.0)
