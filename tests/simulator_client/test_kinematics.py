"""Kinematics, contact and the paper's routes (no network, no CSI)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from simulator_client.robot import epuck2
from simulator_client.route import simulate
from simulator_client.world import Box, Case, Pose, load_case


def _case(**changes: object) -> Case:
    return dataclasses.replace(load_case("TC1"), **changes)  # type: ignore[arg-type]


def test_straight_line_distance_is_speed_times_time() -> None:
    robot = epuck2()
    pose = Pose(-1.0, 3.0, 0.3)
    for _ in range(100):
        pose = robot.integrate(pose, 3.0, 3.0, 0.086)
    # 3 rad/s * 0.02 m = 0.06 m/s for 8.6 s, along the heading.
    assert np.hypot(pose.x + 1.0, pose.y - 3.0) == pytest.approx(0.06 * 8.6, abs=1e-12)
    assert np.arctan2(pose.y - 3.0, pose.x + 1.0) == pytest.approx(0.3, abs=1e-12)
    assert pose.yaw == pytest.approx(0.3)


def test_tc1_is_a_straight_line_of_the_expected_length() -> None:
    route = simulate("TC1")
    assert len(route) == 280  # 24 s / 0.086 s = 279 steps (+ the start)
    assert route.dt == 0.086
    assert route.path_length_m() == pytest.approx(279 * 0.086 * 0.06, rel=1e-12)
    assert np.ptp(route.yaw_rad) == pytest.approx(0.0, abs=1e-12)
    assert not route.contact.any()


def test_turning_radius_and_exact_arc() -> None:
    robot = epuck2()
    left, right = 2.0, 4.0
    radius = robot.axle_length_m / 2 * (left + right) / (right - left)
    assert robot.turning_radius_m(left, right) == pytest.approx(0.078)
    assert radius == pytest.approx(0.078)
    start = Pose(0.0, 0.0, 0.7)
    centre = np.array([-radius * np.sin(0.7), radius * np.cos(0.7)])  # to the left: a left turn
    pose = start
    for _ in range(200):
        pose = robot.integrate(pose, left, right, 0.086)
        assert np.hypot(pose.x - centre[0], pose.y - centre[1]) == pytest.approx(radius, abs=1e-12)
    # Exact integration: one long step lands where many short ones do.
    one = robot.integrate(start, left, right, 200 * 0.086)
    assert (one.x, one.y) == pytest.approx((pose.x, pose.y), abs=1e-9)
    assert robot.turning_radius_m(3.0, 3.0) == float("inf")


def test_spin_in_place_does_not_move() -> None:
    robot = epuck2()
    pose = robot.integrate(Pose(0.1, 0.2, 0.0), -1.0, 1.0, 0.086)
    assert (pose.x, pose.y) == (0.1, 0.2)
    assert pose.yaw == pytest.approx(0.02 * 2 / 0.052 * 0.086)


def test_wheel_speed_limit_is_enforced() -> None:
    with pytest.raises(ValueError, match="exceeds"):
        epuck2().integrate(Pose(0, 0, 0), 8.0, 8.0, 0.1)


def test_never_passes_through_a_wall() -> None:
    case = _case(start=Pose(-0.4, 3.4, 0.0), avoidance=False, duration_s=10.0)
    route = simulate(case)
    r = epuck2().body_radius_m
    assert route.contact.any()
    assert (route.xy_m[:, 0] <= case.arena.free_x[1] - r + 1e-12).all()
    assert route.xy_m[-1, 0] == pytest.approx(case.arena.free_x[1] - r, abs=1e-6)


def test_never_passes_through_a_rotated_box() -> None:
    box = Box(-0.8, 3.4, 0.1, np.pi / 4)
    case = _case(start=Pose(-1.2, 3.4, 0.0), avoidance=False, duration_s=15.0, obstacles=(box,))
    route = simulate(case)
    r = epuck2().body_radius_m
    gaps = box.distance(route.xy_m)
    assert route.contact.any()
    assert (gaps >= r - 1e-12).all()
    # Head-on into the corner: it stops where the disc touches the vertex.
    assert route.xy_m[-1, 0] == pytest.approx(-0.8 - 0.05 * np.sqrt(2) - r, abs=1e-6)


@pytest.mark.parametrize("name", ["TC1", "TC2", "TC3"])
def test_paper_routes_stay_free_and_are_deterministic(name: str) -> None:
    case = load_case(name)
    a, b = simulate(name), simulate(name)
    np.testing.assert_array_equal(a.xy_m, b.xy_m)
    r = epuck2().body_radius_m
    assert all(case.disc_is_free(x, y, r) for x, y in a.xy_m)
    assert a.t_s[-1] <= case.duration_s


def test_avoidance_turns_away_from_obstacles() -> None:
    route = simulate("TC3")
    turning = route.wheels_rad_s[:, 0] != route.wheels_rad_s[:, 1]
    assert turning.any() and not turning.all()
    fired = (route.readings[:, [0, 1, 2, 5, 6, 7]] > 80).any(axis=1)
    assert (fired[turning]).all()  # turns only while a front sensor fires


def test_kidnapping_teleports_at_its_time() -> None:
    route = simulate("TC3")
    case = load_case("TC3")
    k = route.kidnap_step
    assert k is not None and case.kidnap_pose is not None and case.kidnap_t_s is not None
    assert route.t_s[k - 1] < case.kidnap_t_s <= route.t_s[k]
    assert tuple(route.xy_m[k]) == (case.kidnap_pose.x, case.kidnap_pose.y)
    assert route.yaw_rad[k] == case.kidnap_pose.yaw
    jump = np.linalg.norm(route.xy_m[k] - route.xy_m[k - 1])
    assert jump > 0.1
    steps = np.linalg.norm(np.diff(route.xy_m, axis=0), axis=1)
    assert route.path_length_m() == pytest.approx(steps.sum() - jump)
    assert simulate("TC2").kidnap_step is None


def test_unknown_case_and_bad_step_are_clear_errors() -> None:
    with pytest.raises(ValueError, match="unknown test case"):
        load_case("TC9")
    with pytest.raises(ValueError, match="positive"):
        simulate("TC1", dt=0.0)
