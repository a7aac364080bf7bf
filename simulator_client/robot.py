"""The e-puck2: exact differential-drive kinematics, eight IR proximity sensors, the avoidance
rule, and the wheel odometry its stepper motors give.

Kinematics integrate the unicycle exactly over a step (an arc of constant curvature), so the
path does not depend on the step size for constant wheel speeds. Sensors cast rays from their
mounting points and turn the distance into the e-puck's raw reading through its lookup curve
(4095 at contact, 67.2 beyond 7 cm), as Webots does.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cache

import numpy as np

from simulator_client.world import Case, Pose, load_robot_facts


def _pairs(raw: list[list[float]]) -> tuple[tuple[float, float], ...]:
    return tuple((float(a), float(b)) for a, b in raw)


@dataclass(frozen=True)
class ProximitySensors:
    """Mounting (robot frame: x forward, y left), bearings and the distance -> value curve."""

    positions_m: tuple[tuple[float, float], ...]
    bearings_rad: tuple[float, ...]
    aperture_rad: float
    lookup: tuple[tuple[float, float], ...]
    #: Rays per sensor spread over the aperture; the nearest hit counts.
    n_rays: int = 3

    @property
    def max_range_m(self) -> float:
        return self.lookup[-1][0]

    def value(self, distance_m: np.ndarray) -> np.ndarray:
        """Raw reading for a distance (piecewise linear; saturates beyond the last entry)."""
        d, v = np.array(self.lookup).T
        return np.interp(np.asarray(distance_m, dtype=float), d, v)

    def rays(self, pose: Pose) -> tuple[np.ndarray, np.ndarray]:
        """World-frame ray origins and unit directions, [8 * n_rays, 2] each, sensor-major."""
        c, s = np.cos(pose.yaw), np.sin(pose.yaw)
        mount = np.array(self.positions_m)
        mx, my = mount[:, 0], mount[:, 1]
        origins = np.stack([pose.x + c * mx - s * my, pose.y + s * mx + c * my], axis=1)
        spread = np.linspace(-self.aperture_rad / 2, self.aperture_rad / 2, self.n_rays)
        if self.n_rays == 1:
            spread = np.zeros(1)
        angles = pose.yaw + np.asarray(self.bearings_rad)[:, None] + spread[None, :]
        directions = np.stack([np.cos(angles), np.sin(angles)], axis=-1).reshape(-1, 2)
        return np.repeat(origins, self.n_rays, axis=0), directions

    def distances(self, case: Case, pose: Pose) -> np.ndarray:
        """Distance seen by each sensor [8], capped at the sensor's range."""
        origins, directions = self.rays(pose)
        hit = case.ray_distances(origins, directions).reshape(len(self.bearings_rad), -1)
        return np.minimum(hit.min(axis=1), self.max_range_m)

    def read(self, case: Case, pose: Pose) -> np.ndarray:
        """The eight raw readings ps0..ps7."""
        return self.value(self.distances(case, pose))


@dataclass(frozen=True)
class AvoidanceRule:
    """The paper's reactive rule: cruise; turn away when a front or side sensor fires.

    The paper turns on the spot (wheels -1 and +1 rad/s). Literally applied in a frictionless
    kinematic world, that spins among the boxes of TC2 for most of the run (a left turn clears
    the right sensors and fires the left ones, and back); Webots' dynamics and sensor noise
    broke the tie for the paper, whose robot crossed the field. ``worlds/epuck2.json`` keeps
    the paper's turn rate but drives it on an arc (inner wheel 0.5, outer 2.5 rad/s), which
    crosses it as the paper's did. With ``commit_turns`` a turn keeps its direction while any
    front sensor still fires (the other usual remedy, off by default).
    """

    cruise_rad_s: float
    threshold: float
    right_sensors: tuple[int, ...]
    left_sensors: tuple[int, ...]
    turn_left: tuple[float, float]
    turn_right: tuple[float, float]
    commit_turns: bool = False

    def decide(self, readings: np.ndarray, turning: int = 0) -> tuple[tuple[float, float], int]:
        """((left, right) wheel speeds in rad/s, turn state: +1 left, -1 right, 0 cruise).

        ``turning`` is the state returned for the previous step.
        """
        right = any(readings[i] > self.threshold for i in self.right_sensors)
        left = any(readings[i] > self.threshold for i in self.left_sensors)
        if self.commit_turns and turning and (left or right):
            return (self.turn_left if turning > 0 else self.turn_right), turning
        if right:
            return self.turn_left, 1
        if left:
            return self.turn_right, -1
        return (self.cruise_rad_s, self.cruise_rad_s), 0


@dataclass(frozen=True)
class WheelOdometry:
    """The e-puck2's odometry: step counts of its two stepper motors, turned into a twist.

    A stepper turns by whole steps (``steps_per_turn`` per revolution), so the counts are the
    commanded rotation quantised; the firmware converts them with the datasheet's wheel radius
    (20.5 mm), while the world's wheels roll with their own (a calibration error it does not
    know). Slip makes a wheel's effective rotation differ from its count by a relative error
    that drifts (first-order Gauss-Markov with ``slip_correlation_s``), larger while turning
    (the wheels scrub); a robot pressed against a box keeps counting steps.
    """

    steps_per_turn: int
    wheel_radius_m: float
    axle_length_m: float
    slip_std: float
    slip_turning_std: float
    slip_correlation_s: float

    @property
    def rad_per_step(self) -> float:
        return 2 * np.pi / self.steps_per_turn

    def twist(self, d_left: float, d_right: float, dt: float) -> tuple[float, float]:
        """(v m/s, omega rad/s) of wheel rotations (rad) over ``dt`` (nominal geometry)."""
        r = self.wheel_radius_m
        return r * (d_left + d_right) / (2 * dt), r * (d_right - d_left) / (self.axle_length_m * dt)

    def twist_variance(
        self, d_left: float, d_right: float, dt: float, turning: bool
    ) -> tuple[float, float]:
        """The variances the robot reports with a twist: quantisation and its slip model."""
        slip = self.slip_turning_std if turning else self.slip_std
        quantum = self.rad_per_step**2 / 6  # two uniform roundings of one step
        wheel = [quantum + (slip * d) ** 2 for d in (d_left, d_right)]
        r2 = (self.wheel_radius_m / dt) ** 2
        floor = 1e-8
        return (
            r2 * (wheel[0] + wheel[1]) / 4 + floor,
            r2 * (wheel[0] + wheel[1]) / self.axle_length_m**2 + floor,
        )


@dataclass(frozen=True)
class EPuck:
    """A differential-drive robot with a disc body."""

    wheel_radius_m: float
    axle_length_m: float
    body_radius_m: float
    sensors: ProximitySensors
    rule: AvoidanceRule
    odometry: WheelOdometry
    max_wheel_rad_s: float = field(default=7.536)

    def body_velocity(self, left_rad_s: float, right_rad_s: float) -> tuple[float, float]:
        """(forward speed m/s, turn rate rad/s) of wheel speeds."""
        r = self.wheel_radius_m
        v = r * (left_rad_s + right_rad_s) / 2
        return v, r * (right_rad_s - left_rad_s) / self.axle_length_m

    def turning_radius_m(self, left_rad_s: float, right_rad_s: float) -> float:
        """Radius of the circle driven at constant wheel speeds (inf when straight)."""
        v, w = self.body_velocity(left_rad_s, right_rad_s)
        return abs(v / w) if w else float("inf")

    def integrate(self, pose: Pose, left_rad_s: float, right_rad_s: float, dt: float) -> Pose:
        """Exact pose after ``dt`` at constant wheel speeds (arc, or segment when straight)."""
        for speed in (left_rad_s, right_rad_s):
            if abs(speed) > self.max_wheel_rad_s + 1e-9:
                raise ValueError(f"wheel speed {speed} rad/s exceeds {self.max_wheel_rad_s}")
        v, w = self.body_velocity(left_rad_s, right_rad_s)
        yaw = pose.yaw + w * dt
        if abs(w * dt) < 1e-12:
            dx, dy = v * dt * np.cos(pose.yaw), v * dt * np.sin(pose.yaw)
        else:
            dx = v / w * (np.sin(yaw) - np.sin(pose.yaw))
            dy = -v / w * (np.cos(yaw) - np.cos(pose.yaw))
        return Pose(pose.x + float(dx), pose.y + float(dy), _wrap(yaw))


def _wrap(angle: float) -> float:
    return float((angle + np.pi) % (2 * np.pi) - np.pi)


@cache
def epuck2() -> EPuck:
    """The e-puck2 of the paper's worlds, from ``worlds/epuck2.json``."""
    raw = load_robot_facts()
    ps = raw["proximity_sensors"]
    av = raw["avoidance"]
    sensors = ProximitySensors(
        positions_m=_pairs(ps["position_m_x_forward_y_left"]),
        bearings_rad=tuple(float(np.deg2rad(b)) for b in ps["bearing_deg"]),
        aperture_rad=float(ps["aperture_rad"]),
        lookup=_pairs(ps["lookup_distance_m_to_value"]),
    )
    rule = AvoidanceRule(
        cruise_rad_s=float(raw["cruise_wheel_speed_rad_s"]),
        threshold=float(av["threshold"]),
        right_sensors=tuple(av["right_sensors"]),
        left_sensors=tuple(av["left_sensors"]),
        turn_left=(float(av["turn_left_wheels_rad_s"][0]), float(av["turn_left_wheels_rad_s"][1])),
        turn_right=(
            float(av["turn_right_wheels_rad_s"][0]),
            float(av["turn_right_wheels_rad_s"][1]),
        ),
        commit_turns=bool(av["commit_turns"]),
    )
    od = raw["odometry"]
    odometry = WheelOdometry(
        steps_per_turn=int(od["steps_per_turn"]),
        wheel_radius_m=float(od["wheel_radius_m"]),
        axle_length_m=float(od["axle_length_m"]),
        slip_std=float(od["slip_std"]),
        slip_turning_std=float(od["slip_turning_std"]),
        slip_correlation_s=float(od["slip_correlation_s"]),
    )
    return EPuck(
        wheel_radius_m=float(raw["wheel_radius_m"]),
        axle_length_m=float(raw["axle_length_m"]),
        body_radius_m=float(raw["diameter_m"]) / 2,
        sensors=sensors,
        rule=rule,
        odometry=odometry,
        max_wheel_rad_s=float(raw["max_wheel_speed_rad_s"]),
    )
