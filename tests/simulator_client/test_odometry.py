"""The e-puck2's wheel odometry and the TC2 route that crosses the boxes."""

from __future__ import annotations

import numpy as np
import pytest

from csi.paper import PATH_LENGTH_MM
from simulator_client.robot import epuck2
from simulator_client.route import simulate, wheel_odometry


def _dead_reckoning(route_name: str, seed: int) -> np.ndarray:
    """Integrate the odometry from the true start (and the true pose after a kidnapping)."""
    route = simulate(route_name)
    odo = wheel_odometry(route, np.random.default_rng(seed))
    x, y, th = route.xy_m[0, 0], route.xy_m[0, 1], route.yaw_rad[0]
    err = [0.0]
    for k in range(1, len(route)):
        mid = th + odo.omega_rad_s[k] * route.dt / 2
        x += odo.v_m_s[k] * np.cos(mid) * route.dt
        y += odo.v_m_s[k] * np.sin(mid) * route.dt
        th += odo.omega_rad_s[k] * route.dt
        if k == route.kidnap_step:
            x, y, th = route.xy_m[k, 0], route.xy_m[k, 1], route.yaw_rad[k]
        err.append(float(np.hypot(x - route.xy_m[k, 0], y - route.xy_m[k, 1])))
    return np.array(err)


def test_counts_are_whole_steps_of_the_stepper() -> None:
    route = simulate("TC1")
    odo = wheel_odometry(route, np.random.default_rng(0))
    e = epuck2().odometry
    assert e.steps_per_turn == 1000 and e.wheel_radius_m == 0.0205 and e.axle_length_m == 0.052
    # v is the mean of the two wheels' counts over each 0.086 s interval: whole steps in sum
    both = 2 * odo.v_m_s[1:] * route.dt / e.wheel_radius_m / e.rad_per_step
    assert np.allclose(both, np.round(both), atol=1e-6)
    assert set(np.round(both).astype(int)) <= set(range(80, 85))  # 41 a wheel, +-1 by slip
    # the firmware's 20.5 mm radius against the world's 20 mm wheels: 2.5 % too fast
    assert odo.v_m_s[1:].mean() == pytest.approx(0.06 * 0.0205 / 0.02, rel=0.01)
    assert (odo.v_var > 0).all() and (odo.omega_var > 0).all()
    assert odo.v_m_s[0] == 0.0 and len(odo) == len(route)


def test_slip_is_seeded_and_dead_reckoning_drifts_slowly() -> None:
    a = wheel_odometry(simulate("TC2"), np.random.default_rng(3))
    b = wheel_odometry(simulate("TC2"), np.random.default_rng(3))
    np.testing.assert_array_equal(a.omega_rad_s, b.omega_rad_s)
    for case in ("TC1", "TC2", "TC3"):
        err = _dead_reckoning(case, seed=1)
        assert err[-1] > 0.001 and err.max() < 0.3, (case, err.max())  # drifts, centimetres


def test_the_reported_variance_covers_the_twist_error() -> None:
    route = simulate("TC2")
    odo = wheel_odometry(route, np.random.default_rng(2))
    robot = epuck2()
    true = np.array([robot.body_velocity(*w) for w in route.wheels_rad_s[:-1]])
    z = (odo.omega_rad_s[1:] - true[:, 1]) / np.sqrt(odo.omega_var[1:])
    assert 0.3 < float(np.sqrt(np.mean(z**2))) < 3.0  # honest to within a factor of a few


def test_tc2_crosses_the_boxes_like_the_paper() -> None:
    route = simulate("TC2")
    length_mm = 1000 * route.path_length_m()
    assert abs(length_mm - PATH_LENGTH_MM["TC2"]) <= 0.10 * PATH_LENGTH_MM["TC2"], length_mm
    left, right = route.wheels_rad_s.T
    on_the_spot = np.sign(left) != np.sign(right)
    assert on_the_spot.mean() <= 0.03
    # it goes through the field: from the top-left start well past the middle of the arena
    assert np.ptp(route.xy_m[:, 0]) > 0.5 and np.ptp(route.xy_m[:, 1]) > 0.5
