"""The ``mcl`` mode (a particle filter) on synthetic routes with known truth: accuracy, outliers,
kidnapping, the area, odometry, determinism and the stored state; and, reported, on the
paper's TC1 recordings (../shared)."""

from __future__ import annotations

import math
import pickle

import numpy as np
import pytest

from service.store.records import SessionRecord
from service.tracking import mcl_cloud, session
from service.tracking.area import Area
from service.tracking.config import KalmanConfig, ParticleTuning
from service.tracking.filter import TrackFilter
from service.tracking.state import FilterState, Odometry, StepResult
from tests.conftest import SHARED, need

MCL = KalmanConfig(mode="mcl")
SIGMA_M = 0.1
R = SIGMA_M**2 * np.eye(2)


def straight(n: int = 100, dt: float = 0.1, speed: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    t = np.arange(n) * dt
    return t, np.stack([0.2 + speed * t, 1.5 + 0.3 * speed * t], axis=1)


def noisy(truth: np.ndarray, sigma: float = SIGMA_M, seed: int = 1) -> np.ndarray:
    return truth + sigma * np.random.default_rng(seed).standard_normal(truth.shape)


def run(f: TrackFilter, t: np.ndarray, z: np.ndarray) -> list[StepResult]:
    return [f.step(zi, float(ti)) for ti, zi in zip(t, z, strict=True)]


def positions(steps: list[StepResult]) -> np.ndarray:
    return np.array([s.x[:2] for s in steps])


def error(est: np.ndarray, truth: np.ndarray) -> np.ndarray:
    return np.linalg.norm(est - truth, axis=1)


def particles(state: FilterState) -> np.ndarray:
    assert state.cloud is not None
    return mcl_cloud.load(state.cloud).p


def test_a_straight_route_is_smoother_than_its_fixes() -> None:
    t, truth = straight()
    z = noisy(truth)
    steps = run(TrackFilter(MCL, R), t, z)
    est = positions(steps)
    assert error(est, truth)[10:].mean() < 0.6 * error(z, truth)[10:].mean()
    last = steps[-1]
    assert last.cloud is not None and last.cloud.shape == (64, 2)
    assert last.P.shape == (4, 4) and np.all(np.linalg.eigvalsh(last.P[:2, :2]) > 0)
    assert last.heading is None and last.wheel_scale is None  # no odometry


def test_one_wild_fix_moves_the_estimate_by_a_few_cm_at_most() -> None:
    t, truth = straight()
    z = noisy(truth, 0.02)
    wild = z.copy()
    wild[50] += (10.0, 0.0)
    clean = positions(run(TrackFilter(MCL, 0.02**2 * np.eye(2)), t, z))
    f = TrackFilter(MCL, 0.02**2 * np.eye(2))
    steps = run(f, t, wild)
    assert not steps[50].accepted and not steps[50].reinitialised
    moved = error(positions(steps)[50:60], clean[50:60])
    assert moved.max() < 0.03, moved


def test_a_kidnapping_is_followed_within_a_few_fixes() -> None:
    t, truth = straight()
    truth[50:] += (1.5, 0.0)
    z = noisy(truth, 0.03)
    steps = run(TrackFilter(MCL, 0.03**2 * np.eye(2)), t, z)
    err = error(positions(steps), truth)
    assert err[48] < 0.05  # on track before it
    assert err[55:].max() < 0.1, err[50:60]
    assert any(s.reinitialised for s in steps[50:56])


def test_no_particle_leaves_the_area() -> None:
    area = Area.box(0.0, 0.0, 2.0, 2.0)
    t, truth = straight(60, speed=0.5)
    truth[:, 1] = 1.95  # along the top wall, fixes falling beyond it
    f = TrackFilter(MCL, R, area=area)
    for ti, zi in zip(t, noisy(truth), strict=True):
        step = f.step(zi, float(ti))
        p = particles(f.state)
        assert mcl_cloud.inside(area, p[:, :2]).all()
        assert area.contains(float(step.x[0]), float(step.x[1]))
        assert step.cloud is not None and mcl_cloud.inside(area, step.cloud).all()


def test_the_state_round_trips_through_the_stores_form() -> None:
    t, truth = straight(30)
    z = noisy(truth)
    f = TrackFilter(MCL, R)
    run(f, t[:20], z[:20])
    record = SessionRecord(model_id="m", kalman=MCL, filter=f.state)
    text = record.model_dump_json()
    assert len(text) < 20_000  # float32 particles, base64
    back = SessionRecord.model_validate_json(text)
    assert back.kalman.mode == "mcl"
    copies = (back.filter, record.clone().filter, pickle.loads(pickle.dumps(f.state)))
    expect = run(TrackFilter(MCL, R, f.state), t[20:], z[20:])
    for again in copies:
        got = run(TrackFilter(MCL, R, again), t[20:], z[20:])
        np.testing.assert_allclose(positions(got), positions(expect), atol=1e-6)


def test_a_record_stored_without_a_cloud_still_loads() -> None:
    record = SessionRecord(model_id="m", filter=FilterState(x=[1.0, 2.0, 0.0, 0.0]))
    raw = record.model_dump(mode="json")
    del raw["filter"]["cloud"]
    back = SessionRecord.model_validate(raw)
    assert back.filter.cloud is None and back.filter.x == [1.0, 2.0, 0.0, 0.0]


def test_the_same_seed_and_frames_give_the_same_answers() -> None:
    t, truth = straight(40)
    z = noisy(truth)
    a = positions(run(TrackFilter(MCL, R), t, z))
    b = positions(run(TrackFilter(MCL, R), t, z))
    other = ParticleTuning(seed=7)
    c = positions(run(TrackFilter(MCL, R, particle=other), t, z))
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c)


def test_a_retried_frame_gets_the_stored_answer() -> None:
    record = session.new_session("m", R, kalman=MCL, pose=[0.2, 1.5])
    t, truth = straight(10)
    z = noisy(truth)
    session.apply_frames(record, R, list(t[1:6]), z[1:6], digests=["d"] * 5)
    before = record.filter.cloud
    again = session.apply_frames(record, R, [float(t[5])], z[5:6], digests=["d"])
    assert again[0] is not None and again[0].replayed
    assert record.filter.cloud == before


def turn(n: int = 120, dt: float = 0.1) -> tuple[np.ndarray, np.ndarray, float, float]:
    """A circle of radius 0.6 m at 0.3 m/s, starting at (1, 1) heading +x."""
    v, omega = 0.3, 0.5
    t = np.arange(n) * dt
    th = omega * t
    truth = np.stack([1.0 + v / omega * np.sin(th), 1.0 + v / omega * (1 - np.cos(th))], axis=1)
    return t, truth, v, omega


def test_odometry_drives_the_unicycle_and_tracks_a_turn_better() -> None:
    t, truth, v, omega = turn()
    z = noisy(truth, 0.1, seed=3)
    odometry = Odometry(v, omega, 0.01**2, 0.02**2)
    with_odo = TrackFilter(MCL, R)
    with_odo.set_pose([1.0, 1.0], t=0.0, heading=0.0)
    steps = [with_odo.step(zi, float(ti), odometry) for ti, zi in zip(t[1:], z[1:], strict=True)]
    without = TrackFilter(MCL, R)
    without.set_pose([1.0, 1.0], t=0.0)
    plain = run(without, t[1:], z[1:])
    e_odo = error(positions(steps), truth[1:]).mean()
    e_plain = error(positions(plain), truth[1:]).mean()
    assert e_odo < 0.7 * e_plain, (e_odo, e_plain)
    last = steps[-1]
    assert last.heading is not None
    truth_heading = omega * t[-1]
    assert abs(math.remainder(last.heading - truth_heading, math.tau)) < 0.2
    assert last.wheel_scale == pytest.approx(1.0, abs=0.05)


def test_an_odometry_only_update_moves_the_cloud() -> None:
    f = TrackFilter(MCL, R)
    f.set_pose([1.0, 1.0], t=0.0, heading=0.0)
    step = f.step(None, 1.0, Odometry(0.5, 0.0, 1e-6, 1e-6))
    assert step.x[0] == pytest.approx(1.5, abs=0.02) and not step.accepted


RECORDINGS = SHARED / "data" / "paper-routes" / "TC1"


def test_mcl_on_the_papers_tc1_recordings_reported() -> None:
    """Reported, not tuned on (a test set): how many of the 16 recordings ``mcl`` (defaults, the
    robot starting at rest as the benchmark's tuned filter does) is at or below min(raw, the
    paper's recorded filter)."""
    need(RECORDINGS.is_dir(), f"the paper's TC1 recordings ({RECORDINGS})")
    from benchmarks import paper_tc1

    recs = paper_tc1.recordings(RECORDINGS)
    assert len(recs) == 16
    area, config = paper_tc1.arena_area(), KalmanConfig(mode="mcl", initial_speed_std=0.1)
    wins, lines = 0, []
    for rec in recs:
        raw = paper_tc1.mean_error_mm(rec.predicted, rec.real)
        recorded = paper_tc1.mean_error_mm(rec.kalman, rec.real)
        ours = paper_tc1.mean_error_mm(paper_tc1.replay(rec, config, area), rec.real)
        wins += ours <= min(raw, recorded)
        lines.append(f"{rec.name}: mcl {ours:.1f} raw {raw:.1f} paper {recorded:.1f} mm")
        assert ours < 2.0 * raw, lines[-1]  # a sanity bound, not a target
    print(f"\nmcl at or below min(raw, paper) in {wins} of 16\n" + "\n".join(lines))
