"""Ray casting and the e-puck's distance -> value curve against hand-computed cases."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from simulator_client.robot import epuck2
from simulator_client.world import Box, Case, Pose, load_case


def _case(*boxes: Box) -> Case:
    return dataclasses.replace(load_case("TC1"), obstacles=boxes)


def test_lookup_curve() -> None:
    sensors = epuck2().sensors
    assert sensors.value(0.0) == 4095
    assert sensors.value(0.01) == 1466
    assert sensors.value(0.025) == pytest.approx((384 + 235) / 2)
    assert sensors.value(0.5) == pytest.approx(67.2)  # beyond range: the last entry
    assert sensors.max_range_m == 0.07


def test_rays_to_the_inner_walls() -> None:
    case = _case()
    x1 = case.arena.free_x[1]
    o = np.array([[x1 - 0.1, 3.4], [x1 - 0.1, 3.4], [x1 - 0.1, 3.4]])
    d = np.array([[1.0, 0.0], [np.cos(np.pi / 3), np.sin(np.pi / 3)], [-1.0, 0.0]])
    hit = case.ray_distances(o, d)
    assert hit[0] == pytest.approx(0.1)
    assert hit[1] == pytest.approx(0.2)  # 0.1 / cos 60 deg
    assert hit[2] == pytest.approx(0.1 + (x1 - case.arena.free_x[0]) - 0.2)


def test_rays_to_a_rotated_box() -> None:
    box = Box(-0.8, 3.4, 0.1, np.pi / 4)
    case = _case(box)
    o = np.array([[-1.0, 3.4], [-1.0, 3.4], [-0.8, 3.4], [-1.0, 3.6]])
    d = np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [1.0, 0.0]])
    hit = case.ray_distances(o, d)
    assert hit[0] == pytest.approx(0.2 - 0.05 * np.sqrt(2))  # onto the near corner
    assert hit[1] == pytest.approx(1.437 - 1.0)  # away from the box: the wall at x = -1.437
    assert hit[2] == 0.0  # from inside
    assert hit[3] == pytest.approx(-0.187 + 1.0)  # passes above the box to the far wall


def test_front_sensor_facing_a_wall() -> None:
    """ps0 and ps7 sit 3 cm ahead, 18.4 deg off the heading; rays span +-0.05 rad."""
    robot = epuck2()
    case = _case()
    x1 = case.arena.free_x[1]
    pose = Pose(x1 - 0.05, 3.4, 0.0)
    # The nearest of the three rays is the one closest to the wall's normal.
    expected = 0.02 / np.cos(np.deg2rad(18.4) - 0.05)
    d = robot.sensors.distances(case, pose)
    assert d[0] == pytest.approx(expected)
    assert d[7] == pytest.approx(expected)
    readings = robot.sensors.read(case, pose)
    assert readings[0] == pytest.approx(384 + (expected - 0.02) / 0.01 * (235 - 384))
    assert readings[2:6] == pytest.approx(67.2)  # sides and back see nothing in range
    (left, right), turn = robot.rule.decide(readings)
    assert (left, right) == robot.rule.turn_left and turn == 1  # right-hand first: turn left
    assert right > left > 0  # on an arc, at the paper's turn rate (wheel difference 2 rad/s)
    assert right - left == pytest.approx(2.0)


def test_side_sensor_sees_a_box() -> None:
    robot = epuck2()
    one_ray = dataclasses.replace(robot.sensors, n_rays=1)
    # ps5 at (0, 3.1 cm) looks straight left; a box 10 cm to the left of the centre.
    box = Box(-0.8, 3.4 + 0.1 + 0.025, 0.05)
    d = one_ray.distances(_case(box), Pose(-0.8, 3.4, 0.0))
    assert d[5] == pytest.approx(0.1 - 0.031)
    assert d[2] == pytest.approx(0.07)  # capped at the range
    (wheels, turn) = robot.rule.decide(one_ray.read(_case(box), Pose(-0.8, 3.4, 0.0)))
    assert wheels == (3.0, 3.0) and turn == 0  # 6.9 cm reads 70 < 80: keep cruising


def test_commit_keeps_turning_while_the_front_fires() -> None:
    literal = epuck2().rule
    assert not literal.commit_turns  # the paper's rule word for word, by default
    readings = np.full(8, 67.2)
    readings[6] = 100.0  # left front fires
    assert literal.decide(readings, turning=0) == (literal.turn_right, -1)
    assert literal.decide(readings, turning=1) == (literal.turn_right, -1)
    committed = dataclasses.replace(literal, commit_turns=True)
    assert committed.decide(readings, turning=1) == (committed.turn_left, 1)  # kept turning left
