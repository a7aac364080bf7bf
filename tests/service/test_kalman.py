"""The tracking filter on its own: synthetic routes with known truth and Gaussian measurements."""

from __future__ import annotations

import numpy as np
import pytest

from service.kalman import (
    KalmanConfig,
    OutOfOrderError,
    TrackFilter,
    process_noise,
    transition,
)

SIGMA_M = 0.1  # measurement noise, m
R = SIGMA_M**2 * np.eye(2)


def straight_route(n: int = 100, dt: float = 0.1, speed: float = 0.5) -> tuple[np.ndarray, ...]:
    t = np.arange(n) * dt
    truth = np.stack([0.2 + speed * t, 1.5 + 0.3 * speed * t], axis=1)
    return t, truth


def run(f: TrackFilter, t: np.ndarray, z: np.ndarray) -> tuple[np.ndarray, list[bool]]:
    out, accepted = [], []
    for ti, zi in zip(t, z, strict=True):
        r = f.step(zi, float(ti))
        out.append(r.x[:2])
        accepted.append(r.accepted)
    return np.array(out), accepted


def test_state_order_is_x_y_vx_vy() -> None:
    F = transition(0.5)
    assert np.allclose(F @ [1.0, 2.0, 3.0, 4.0], [2.5, 4.0, 3.0, 4.0])
    Q = process_noise(0.5, 2.0)
    # position variance dt^4/4 * var on x and y, velocity variance dt^2 * var on vx and vy
    assert np.allclose(np.diag(Q), [0.5**4 / 4 * 2, 0.5**4 / 4 * 2, 0.25 * 2, 0.25 * 2])
    assert Q[0, 1] == 0.0 and Q[0, 2] > 0.0  # x couples with vx, not with y


def test_straight_line_filtered_error_below_raw() -> None:
    rng = np.random.default_rng(0)
    t, truth = straight_route()
    z = truth + rng.normal(0.0, SIGMA_M, truth.shape)
    est, accepted = run(TrackFilter(KalmanConfig(process_noise=0.05), R), t, z)
    raw = np.linalg.norm(z - truth, axis=1)[20:].mean()
    filtered = np.linalg.norm(est - truth, axis=1)[20:].mean()
    assert filtered < 0.6 * raw, (filtered, raw)
    assert np.mean(accepted) > 0.95  # the gate lets honest measurements through


def test_kidnap_recovered_in_a_few_frames_by_tuned_not_by_paper() -> None:
    rng = np.random.default_rng(1)
    t, truth = straight_route(n=80)
    truth[40:] += [2.0, 1.5]  # kidnapped at frame 40
    z = truth + rng.normal(0.0, SIGMA_M, truth.shape)
    cfg = KalmanConfig(process_noise=0.05, reinit_after=3)
    est, accepted = run(TrackFilter(cfg, R), t, z)
    err = np.linalg.norm(est - truth, axis=1)
    assert not any(accepted[40:42])  # the jump is first gated out...
    assert err[43:].max() < 5 * SIGMA_M  # ...then the filter restarts there and follows
    paper_est, _ = run(TrackFilter(KalmanConfig(mode="paper"), R), t, z)
    paper_err = np.linalg.norm(paper_est - truth, axis=1)
    assert paper_err[43:50].mean() > 5 * err[43:50].mean()  # the paper's filter lags behind


def test_out_of_order_frame_refused_and_state_untouched() -> None:
    f = TrackFilter(KalmanConfig(), R)
    f.step(np.array([1.0, 2.0]), 1.0)
    f.step(np.array([1.1, 2.0]), 1.1)
    before = (list(f.state.x or []), f.state.t)
    with pytest.raises(OutOfOrderError, match="older"):
        f.step(np.array([1.0, 2.0]), 1.05)
    assert (f.state.x, f.state.t) == before


def test_paper_mode_takes_the_start_pose_as_exact() -> None:
    f = TrackFilter(KalmanConfig(mode="paper"), R)
    f.set_pose([1.0, 2.0])
    r = f.step(np.array([3.0, 3.0]), 0.0)  # dt = 0: only Q = 0.5 I was added to P0
    gain = 0.5 / (0.5 + 40.0)  # position prior 0 + Q, against R = 40
    assert np.allclose(r.x[:2], [1.0 + gain * 2.0, 2.0 + gain * 1.0])
    assert r.P[2, 2] == pytest.approx(1000.5)


def test_set_pose_none_restarts_at_next_measurement() -> None:
    f = TrackFilter(KalmanConfig(), R)
    f.step(np.array([1.0, 2.0]), 0.0)
    f.set_pose(None)
    r = f.step(np.array([5.0, 5.0]), 0.1)
    assert r.reinitialised and np.allclose(r.x[:2], [5.0, 5.0])


def test_long_silence_restarts_at_the_next_frame() -> None:
    f = TrackFilter(KalmanConfig(max_gap_s=60.0), R)
    f.step(np.array([1.0, 2.0]), 0.0)
    f.step(np.array([1.1, 2.0]), 0.1)
    r = f.step(np.array([3.0, 1.0]), 1e9)  # days later: no prediction overflow, a restart
    assert r.reinitialised and np.allclose(r.x, [3.0, 1.0, 0.0, 0.0])
    assert np.isfinite(r.P).all()


def test_api_options_mirror_the_filter_config() -> None:
    from dataclasses import fields

    from service.schemas import KalmanOptions

    assert set(KalmanOptions.model_fields) - {"enabled"} == {f.name for f in fields(KalmanConfig)}
