"""Re-localisation: a kidnapping is followed within a few fixes, with and without odometry,
while fixes that err far beyond their stated covariance (a model's uncertainty on noisy CSI)
and scattered outliers never trigger it; a single fix beyond ``jump_chi2`` does, at once."""

from __future__ import annotations

import numpy as np
import pytest

from service.tracking import motion
from service.tracking.config import FilterTuning, KalmanConfig, KalmanMode
from service.tracking.filter import TrackFilter
from service.tracking.state import Odometry

DT = 0.086  # the simulator's step; odometry at every step
FRAME_EVERY = 2  # a fix every other step: about 5.8 per second
SPEED = 0.06  # m/s, the e-puck2's cruise
STATED_M = 0.05  # the fixes' stated 1-sigma per axis (the bundle's uncertainty output)
KIDNAP = np.array([0.7, 0.75])  # about 1 m, at step KIDNAP_STEP
KIDNAP_STEP = 240


def _truth(k: int, kidnapped: bool) -> np.ndarray:
    xy = np.array([-1.3 + SPEED * DT * k, 3.2 + 0.2 * SPEED * DT * k])
    return xy + KIDNAP if kidnapped and k >= KIDNAP_STEP else xy


def _run(
    error_m: float,
    odometry: bool,
    kidnapped: bool,
    seed: int,
    steps: int = 480,
    config: KalmanConfig | None = None,
    outlier_at: int | None = None,
    stated_m: float = STATED_M,
    burst_at: tuple[int, ...] = (),
    tuning: FilterTuning | None = None,
) -> tuple[list[bool], np.ndarray, np.ndarray]:
    """Fixes that err ``error_m`` per axis while stating ``stated_m`` (the one at step
    ``outlier_at`` 1 m off, those at ``burst_at`` 0.5 m off the same way), from a model whose
    own error (the session's covariance) is ``STATED_M``; reinitialisations per fix, the
    filtered and the raw errors (m)."""
    rng = np.random.default_rng(seed)
    R = stated_m**2 * np.eye(2)
    f = TrackFilter(
        config or KalmanConfig(initial_speed_std=0.1),
        STATED_M**2 * np.eye(2),
        tuning=tuning or FilterTuning(),
    )
    heading = float(np.arctan2(0.2, 1.0))
    f.set_pose(list(_truth(0, kidnapped)), t=0.0, heading=heading if odometry else None)
    reinit, err, raw = [], [], []
    v = SPEED * np.hypot(1.0, 0.2)
    for k in range(1, steps):
        truth = _truth(k, kidnapped)
        twist = Odometry(v * (1 + rng.normal(0, 0.02)), 0.0, 1e-5, 1e-4) if odometry else None
        if k % FRAME_EVERY:
            if odometry:
                f.step(None, k * DT, twist)
            continue
        z = truth + rng.normal(0.0, error_m, 2)
        if k == outlier_at:
            z = truth + np.array([0.6, -0.8])
        if k in burst_at:
            z = truth + np.array([0.3, 0.4]) + rng.normal(0.0, error_m, 2)
        r = f.step(z, k * DT, twist, R)
        reinit.append(r.reinitialised)
        err.append(float(np.linalg.norm(r.x[:2] - truth)))
        raw.append(float(np.linalg.norm(z - truth)))
    return reinit, np.array(err), np.array(raw)


@pytest.mark.parametrize("odometry", [False, True])
@pytest.mark.parametrize("error_m", [STATED_M, 4 * STATED_M, 8 * STATED_M])
def test_fixes_erring_beyond_their_stated_sigma_never_relocalise(
    odometry: bool, error_m: float
) -> None:
    for seed in range(3):
        reinit, err, raw = _run(error_m, odometry, kidnapped=False, seed=seed)
        assert not any(reinit), (seed, reinit.index(True))
        assert err[20:].mean() < (0.5 if odometry else 1.0) * raw[20:].mean()


@pytest.mark.parametrize("odometry", [False, True])
@pytest.mark.parametrize("error_m", [STATED_M, 2 * STATED_M])
def test_a_kidnapping_is_followed_within_2_s(odometry: bool, error_m: float) -> None:
    first = KIDNAP_STEP // FRAME_EVERY - 1  # index of the first fix after the jump
    per_second = 1 / (FRAME_EVERY * DT)
    for seed in range(3):
        reinit, err, _ = _run(error_m, odometry, kidnapped=True, seed=seed)
        assert not any(reinit[:first]), seed
        assert any(reinit[first : first + int(2 * per_second)]), seed
        settled = err[first + int(2 * per_second) :]
        assert np.median(settled) < 2 * error_m, (seed, np.median(settled))


@pytest.mark.parametrize(("odometry", "at_least"), [(False, 12), (True, 10)])
def test_noisy_fixes_that_state_their_noise_follow_a_kidnapping(
    odometry: bool, at_least: int
) -> None:
    """Fixes of noisy frames err 0.25 m and say so (the noise expert's uncertainty), from a
    model whose own error is 0.05 m: no single fix tells a 1 m kidnapping from the noise, but
    the noise is independent from frame to frame, so the mean of two rejected fixes can.

    Counted over 12 runs (back on track: the median error from 2 s after the jump on below the
    fixes' 0.25 m), with no false re-localisation in the same runs without the jump. With
    odometry, a confident dead-reckoned track lets some of these fixes through the gate one by
    one; they would raise the misfit until no fix moves the track (4 of the 12 dragged so
    before the wider group of four was judged too; 2 still do, where no group of four showed
    the jump beyond chi-square 18.4 before the misfit rose)."""
    first = KIDNAP_STEP // FRAME_EVERY - 1
    settled_from = first + int(2 / (FRAME_EVERY * DT))
    noisy = 0.25
    followed = 0
    for seed in range(12):
        _, err, _ = _run(noisy, odometry, kidnapped=True, seed=seed, stated_m=noisy)
        followed += bool(np.median(err[settled_from:]) < noisy)
        reinit, _, _ = _run(noisy, odometry, kidnapped=False, seed=seed, stated_m=noisy)
        assert not any(reinit), seed
    assert followed >= at_least


@pytest.mark.parametrize("odometry", [False, True])
def test_one_fix_beyond_jump_chi2_relocalises_at_once(odometry: bool) -> None:
    """A kidnapping by 1 m against fixes of 5 cm is 400 chi-square units away: the first fix
    after it moves the track; with the rule off (``jump_chi2`` 1e12) the second does."""
    first = KIDNAP_STEP // FRAME_EVERY - 1
    off = KalmanConfig(initial_speed_std=0.1, jump_chi2=1e12)
    for seed in range(3):
        reinit, err, raw = _run(STATED_M, odometry, kidnapped=True, seed=seed)
        assert reinit.index(True) == first and err[first] == pytest.approx(raw[first]), seed
        reinit, _, _ = _run(STATED_M, odometry, kidnapped=True, seed=seed, config=off)
        assert reinit.index(True) == first + 1, seed


def test_a_single_wild_fix_costs_one_frame() -> None:
    """The price of the single-fix rule: a confident fix 1 m off (20 sigma; the bundles' own
    fixes never went beyond 12; a body blocking the line of sight can make one) moves the
    track, and the next fix takes it back to the track it left, without re-localising."""
    at = 200  # a fix step
    i = at // FRAME_EVERY - 1
    for seed in range(3):
        reinit, err, raw = _run(STATED_M, False, kidnapped=False, seed=seed, outlier_at=at)
        assert [j for j, r in enumerate(reinit) if r] == [i], seed
        assert err[i] > 0.5 and np.all(err[i + 1 : i + 20] < 2 * STATED_M), seed


def test_scattered_outliers_with_odometry_never_relocalise() -> None:
    """Bursts of wild fixes, each somewhere else, against a confident dead-reckoned track.

    (Two wild fixes that land within a few sigma of each other are, to this test, a kidnapping:
    ``reinit_after=3`` asks for three; and each is 10-30 sigma off, so the single-fix rule is
    off here: ``jump_chi2`` 1e12.)"""
    rng = np.random.default_rng(9)
    R = STATED_M**2 * np.eye(2)
    f = TrackFilter(KalmanConfig(jump_chi2=1e12), R)
    f.set_pose(list(_truth(0, False)), t=0.0, heading=float(np.arctan2(0.2, 1.0)))
    v = SPEED * np.hypot(1.0, 0.2)
    angle = 0.0
    for k in range(1, 400):
        truth = _truth(k, False)
        z = truth + rng.normal(0.0, STATED_M, 2)
        if k % 100 < 8:  # four fixes in a burst, 0.5-1.5 m off, a quarter turn apart
            angle = rng.uniform(0, 2 * np.pi) if k % 100 == 0 else angle + np.pi / 2
            z = truth + rng.uniform(0.5, 1.5) * np.array([np.cos(angle), np.sin(angle)])
        r = f.step(z if k % FRAME_EVERY == 0 else None, k * DT, Odometry(v, 0.0, 1e-5, 1e-4))
        assert not r.reinitialised, k
    assert np.linalg.norm(r.x[:2] - truth) < 2 * STATED_M


def test_two_agreeing_outliers_are_taken_back_with_odometry() -> None:
    """Two consecutive fixes 0.5 m off the same way look like a kidnapping, and the track
    re-localises at them; the dead-reckoned track it left explains the fixes that follow, and
    at the next one here the filter goes back to it. Without that (``revert_llr`` infinite)
    the new track, which lost its heading, takes seconds to settle (a second after the jump it
    was 65-480 mm off in these runs, against 5-10 mm)."""
    burst = (200, 202)  # two consecutive fix steps
    i = burst[1] // FRAME_EVERY - 1  # the second one's fix
    soon = int(1 / (FRAME_EVERY * DT))  # fixes in 1 s
    never = FilterTuning(revert_llr=float("inf"))
    for seed in range(3):
        reinit, err, _ = _run(STATED_M, True, kidnapped=False, seed=seed, burst_at=burst)
        assert [j for j, r in enumerate(reinit) if r] == [i], seed
        assert err[i] > 0.3 and np.all(err[i + soon : i + 4 * soon] < STATED_M), seed
        reinit, kept, _ = _run(
            STATED_M, True, kidnapped=False, seed=seed, burst_at=burst, tuning=never
        )
        assert [j for j, r in enumerate(reinit) if r] == [i], seed
        assert kept[i + soon : i + 2 * soon].mean() > 2 * err[i + soon : i + 2 * soon].mean()


def test_a_session_stored_while_the_left_track_is_judged_resumes_exactly() -> None:
    """The left track is part of the stored state (the JSON a session store keeps); the frame
    that goes back to it says so."""
    from service.store.records import SessionRecord

    rng = np.random.default_rng(0)
    R = STATED_M**2 * np.eye(2)
    config = KalmanConfig(initial_speed_std=0.1)
    f = TrackFilter(config, R)
    f.set_pose(list(_truth(0, False)), t=0.0, heading=float(np.arctan2(0.2, 1.0)))
    twist = Odometry(SPEED * np.hypot(1.0, 0.2), 0.0, 1e-5, 1e-4)
    resumed, judged, reverted = None, False, []
    for k in range(1, 240):
        z = None
        if k % FRAME_EVERY == 0:
            z = _truth(k, False) + rng.normal(0.0, STATED_M, 2)
            if k in (200, 202):
                z += np.array([0.3, 0.4])
        r = f.step(z, k * DT, twist, R)
        if r.reverted:
            reverted.append(k)
        if resumed is not None:
            again = resumed.step(z, k * DT, twist, R)
            assert np.array_equal(again.x, r.x) and np.array_equal(again.P, r.P), k
            judged |= f.state.left_track is None
        if k == 202:
            assert r.reinitialised and f.state.left_track is not None
            stored = SessionRecord(model_id="m", filter=f.state).model_dump_json()
            resumed = TrackFilter(config, R, SessionRecord.model_validate_json(stored).filter)
    assert judged and reverted == [204]  # the first fix after the two outliers
    assert np.linalg.norm(r.x[:2] - _truth(239, False)) < 2 * STATED_M


def _turned_kidnap_run(
    turn: float, seed: int, steps: int = 480
) -> tuple[TrackFilter, list[bool], np.ndarray, float]:
    """A robot kidnapped by ``KIDNAP`` and turned by ``turn`` (rad), as TC3's is, then on an
    arc (0.3 rad/s, which a constant-velocity track cannot follow); fixes of ``STATED_M``.
    The filter, its reinitialisations per fix, the filtered errors (m) and the final heading."""
    rng = np.random.default_rng(seed)
    R = STATED_M**2 * np.eye(2)
    f = TrackFilter(KalmanConfig(initial_speed_std=0.1), R)
    pose = np.array([-1.3, 3.2, float(np.arctan2(0.2, 1.0))])
    f.set_pose(list(pose[:2]), t=0.0, heading=float(pose[2]))
    reinit, err = [], []
    for k in range(1, steps):
        omega = 0.3 if k >= KIDNAP_STEP else 0.0
        if k == KIDNAP_STEP:
            pose = pose + np.array([*KIDNAP, turn])
        mid = pose[2] + 0.5 * omega * DT
        pose = pose + np.array([SPEED * DT * np.cos(mid), SPEED * DT * np.sin(mid), omega * DT])
        twist = Odometry(SPEED * (1 + rng.normal(0, 0.02)), omega + rng.normal(0, 0.01), 1e-5, 1e-4)
        if k % FRAME_EVERY:
            f.step(None, k * DT, twist)
            continue
        r = f.step(pose[:2] + rng.normal(0.0, STATED_M, 2), k * DT, twist, R)
        reinit.append(r.reinitialised)
        err.append(float(np.linalg.norm(r.x[:2] - pose[:2])))
    return f, reinit, np.array(err), float(pose[2])


@pytest.mark.parametrize("turn", [np.pi / 2, np.pi, -2 * np.pi / 3])
def test_a_kidnapping_that_turns_the_robot_finds_its_heading_with_odometry(turn: float) -> None:
    """The kidnapped robot's heading is unknown: a bank of heading hypotheses, each driven by
    the odometry, finds it from the fixes that follow, on an arc, and becomes one track that
    dead-reckons between the fixes again: from 4 s after the jump on, within 0.4 of the fixes'
    error (a constant-velocity track until its velocity gives the heading, the alternative, was
    12-40 mm off in these runs)."""
    first = KIDNAP_STEP // FRAME_EVERY - 1
    settled_from = first + int(4 / (FRAME_EVERY * DT))
    for seed in range(3):
        f, reinit, err, heading = _turned_kidnap_run(turn, seed)
        # at the first fix after the jump, or the second when the fixes' misfit before it
        # (it scales the single-fix rule) is above 2: the odometry track follows its fixes
        # closely (odometry_fix_covariance_scale), so its residuals scatter more
        assert reinit.index(True) in (first, first + 1), seed
        assert err[settled_from:].mean() < 0.4 * STATED_M, (seed, err[settled_from:].mean())
        assert not f.state.hypotheses, seed  # resolved
        assert f.state.x is not None
        assert abs(motion.wrap(f.state.x[2] - heading)) < np.radians(10), seed


@pytest.mark.parametrize("mode", ["tuned", "paper"])
def test_the_health_figure_counts_accepted_fixes_that_do_not_relocalise(mode: KalmanMode) -> None:
    """``fix_nis`` is an accepted fix's NIS; a re-localisation (its distance tells how far the
    robot went, not how the model errs) and a rejected fix give none, nor does ``paper``."""
    f = TrackFilter(KalmanConfig(mode=mode, initial_speed_std=0.1), STATED_M**2 * np.eye(2))
    f.set_pose([0.0, 0.0], t=0.0)
    rng = np.random.default_rng(0)
    steps = [f.step(rng.normal(0.0, STATED_M, 2), 0.2 * k) for k in range(1, 30)]
    if mode == "paper":
        assert all(s.fix_nis is None for s in steps)
        return
    assert all(s.accepted and s.fix_nis == s.mahalanobis2 for s in steps)
    assert 0.5 < np.mean([s.fix_nis for s in steps]) < 4.0
    rejected = f.step(np.array([0.3, 0.0]), 6.2)  # 6 sigma: gated out, no kidnapping yet
    assert not rejected.accepted and rejected.fix_nis is None
    jump = f.step(np.array([1.0, 0.8]), 6.4)  # beyond jump_chi2: re-localises at once
    assert jump.reinitialised and jump.mahalanobis2 is not None and jump.fix_nis is None
