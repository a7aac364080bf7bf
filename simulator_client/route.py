"""Drive the robot through a test case: the true route, one pose per simulation step.

Each step reads the sensors, applies the avoidance rule, integrates the pose exactly over the
true step (0.086 s, the paper's worlds' basic time step) and resolves contact: a move that would
make the body overlap a wall or a box is cut back (by bisection) to the last free point, so the
robot never passes through anything. The kidnapping teleports the robot at its time.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from simulator_client.robot import EPuck, epuck2
from simulator_client.world import Case, Pose, load_case

_BISECTION_STEPS = 30


@dataclass(frozen=True)
class Route:
    """The true route: arrays over the simulation steps ``k = 0 .. n`` at ``t = k * dt``."""

    case: str
    dt: float
    t_s: np.ndarray  # [n + 1]
    xy_m: np.ndarray  # [n + 1, 2]
    yaw_rad: np.ndarray  # [n + 1]
    wheels_rad_s: np.ndarray  # [n + 1, 2], the command applied from each step on
    readings: np.ndarray  # [n + 1, 8], ps0..ps7 at each step
    contact: np.ndarray  # [n + 1] bool, the step's move was cut short by contact
    #: Index of the first step after the kidnapping (the teleported pose), or None.
    kidnap_step: int | None

    def __len__(self) -> int:
        return len(self.t_s)

    @property
    def xy_mm(self) -> np.ndarray:
        return 1000.0 * self.xy_m

    def path_length_m(self) -> float:
        """Distance driven, not counting the kidnapping's jump."""
        steps = np.linalg.norm(np.diff(self.xy_m, axis=0), axis=1)
        if self.kidnap_step is not None:
            steps[self.kidnap_step - 1] = 0.0
        return float(steps.sum())


def _free_move(case: Case, robot: EPuck, start: Pose, end: Pose) -> tuple[Pose, bool]:
    """``end``, or the farthest free point on the way there (heading kept) if it collides."""
    r = robot.body_radius_m
    if case.disc_is_free(end.x, end.y, r):
        return end, False
    dx, dy = end.x - start.x, end.y - start.y
    lo, hi = 0.0, 1.0  # lo: known free fraction of the move
    for _ in range(_BISECTION_STEPS):
        mid = (lo + hi) / 2
        if case.disc_is_free(start.x + mid * dx, start.y + mid * dy, r):
            lo = mid
        else:
            hi = mid
    return Pose(start.x + lo * dx, start.y + lo * dy, end.yaw), True


def simulate(case: Case | str, robot: EPuck | None = None, dt: float | None = None) -> Route:
    """The route of ``case`` (deterministic: no randomness in the kinematics or the rule)."""
    case = load_case(case) if isinstance(case, str) else case
    robot = robot or epuck2()
    dt = case.arena.simulation_step_s if dt is None else float(dt)
    if not dt > 0:
        raise ValueError(f"time step must be positive, got {dt}")
    n = int(np.floor(case.duration_s / dt + 1e-9))
    if not case.disc_is_free(case.start.x, case.start.y, robot.body_radius_m):
        raise ValueError(f"{case.name}: the start pose collides with a wall or a box")
    kidnap_step = None if case.kidnap_t_s is None else int(np.ceil(case.kidnap_t_s / dt - 1e-9))
    xy = np.empty((n + 1, 2))
    yaw = np.empty(n + 1)
    wheels = np.empty((n + 1, 2))
    readings = np.empty((n + 1, len(robot.sensors.bearings_rad)))
    contact = np.zeros(n + 1, dtype=bool)
    pose, turning = case.start, 0
    for k in range(n + 1):
        if k == kidnap_step and case.kidnap_pose is not None:
            pose = case.kidnap_pose
        xy[k], yaw[k] = (pose.x, pose.y), pose.yaw
        readings[k] = robot.sensors.read(case, pose)
        if case.avoidance:
            (left, right), turning = robot.rule.decide(readings[k], turning)
        else:
            left = right = robot.rule.cruise_rad_s
        wheels[k] = left, right
        if k < n:
            pose, contact[k] = _free_move(case, robot, pose, robot.integrate(pose, left, right, dt))
    return Route(
        case=case.name,
        dt=dt,
        t_s=dt * np.arange(n + 1),
        xy_m=xy,
        yaw_rad=yaw,
        wheels_rad_s=wheels,
        readings=readings,
        contact=contact,
        kidnap_step=kidnap_step if kidnap_step is not None and kidnap_step <= n else None,
    )


@dataclass(frozen=True)
class OdometryTrack:
    """The twist the robot's odometry reports at each step ``k`` for the step before it (row 0:
    at rest), as nav_msgs/Odometry would carry it: m/s, rad/s and their variances."""

    t_s: np.ndarray  # [n + 1]
    v_m_s: np.ndarray  # [n + 1]
    omega_rad_s: np.ndarray  # [n + 1]
    v_var: np.ndarray  # [n + 1]
    omega_var: np.ndarray  # [n + 1]

    def __len__(self) -> int:
        return len(self.t_s)


def wheel_odometry(
    route: Route, rng: np.random.Generator, robot: EPuck | None = None
) -> OdometryTrack:
    """What the e-puck2's step counters say along ``route`` (see :class:`WheelOdometry`).

    Each wheel turns as commanded over each step; its count is that rotation times a slowly
    drifting slip factor, quantised to whole steps (cumulative, so rounding never drifts).
    """
    robot = robot or epuck2()
    odo = robot.odometry
    n = len(route)
    dt = route.dt
    commanded = route.wheels_rad_s[:-1] * dt  # [n, 2] rotation over each step, rad
    turning = route.wheels_rad_s[:-1, 0] != route.wheels_rad_s[:-1, 1]
    keep = float(np.exp(-dt / odo.slip_correlation_s))
    slip = np.zeros(2)
    effective = np.empty_like(commanded)
    for k in range(n - 1):
        std = odo.slip_turning_std if turning[k] else odo.slip_std
        slip = keep * slip + np.sqrt(1 - keep**2) * std * rng.standard_normal(2)
        effective[k] = commanded[k] * (1 + slip)
    counts = np.floor(np.cumsum(effective, axis=0) / odo.rad_per_step + 0.5)
    counted = np.diff(np.vstack([np.zeros((1, 2)), counts]), axis=0) * odo.rad_per_step
    v = np.zeros(n)
    w = np.zeros(n)
    v_var = np.full(n, 1e-8)
    w_var = np.full(n, 1e-8)
    for k in range(n - 1):
        d_left, d_right = counted[k]
        v[k + 1], w[k + 1] = odo.twist(d_left, d_right, dt)
        v_var[k + 1], w_var[k + 1] = odo.twist_variance(d_left, d_right, dt, bool(turning[k]))
    return OdometryTrack(route.t_s.copy(), v, w, v_var, w_var)
