"""The ``mcl`` mode: Monte Carlo localisation of a session's robot, a particle filter over
``[x, y, heading, speed, wheel scale]`` (:mod:`service.tracking.mcl_cloud`).

- **Motion**: with odometry, the unicycle: each particle moves along an arc by its own wheel
  scale times a draw of the latest twist (held until the next; its stated variances times
  :attr:`~service.tracking.config.FilterTuning.odometry_variance_scale`), and its scale walks
  (``scale_var``); without, a constant-velocity random walk (white acceleration,
  ``KalmanConfig.process_noise``).
- **Measurement**: a fix's Gaussian likelihood under its own covariance (the bundle's per-frame
  std and correlation) times ``fix_covariance_scale`` (``odometry_fix_covariance_scale`` with
  odometry), as the tuned filter weighs its fixes, plus a uniform floor
  (:attr:`~service.tracking.config.ParticleTuning.outlier_chi2`): a fix far from every particle
  leaves the weights as they were.
- **Area**: a hard constraint: a particle that leaves it gets weight zero (and is resampled
  away at once); a particle drawn outside is drawn again, then projected in.
- **Recovery** (augmented MCL): the short and long averages of the fixes' mean likelihood; once
  the short one falls below ``inject_below`` of the long one, a share of the cloud is drawn
  anew around the fix (its own covariance; the heading uniform when the robot has odometry).
- **Resampling**: low-variance (systematic), when the effective sample size falls below
  ``resample_ess`` of the count, or to inject.

The answer is the posterior's weighted moments (before any injection, which the next fix
judges), the heading once the cloud agrees on it and the wheel scale (with odometry), and a
few of the cloud's points. The cloud and the generator's state live in
:class:`~service.tracking.state.FilterState`, so a session resumes (and a stored state replays)
to the same answers.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from service.tracking import motion
from service.tracking.area import Area
from service.tracking.config import FilterTuning, KalmanConfig, ParticleTuning
from service.tracking.errors import NotInitialisedError, check_order
from service.tracking.fixes import FIT_FIXES, fix_misfit, outside_share, scaled
from service.tracking.mcl_cloud import (
    Cloud,
    H,
    S,
    V,
    X,
    Y,
    agreed_heading,
    chord,
    empty,
    gaussian,
    generator,
    inside,
    into,
    load,
    moments,
    points,
    position_moments,
    systematic,
)
from service.tracking.state import FilterState, Odometry, StepResult

#: A given pose's spread: position (m^2), heading (rad).
_EXACT_VAR = 1e-6
_EXACT_HEADING_STD = 0.01


@dataclass
class ParticleFilter:
    """One frame's work on a session's cloud; ``state`` is changed in place. ``R`` is the
    session's default fix covariance (m^2)."""

    config: KalmanConfig
    R: np.ndarray
    state: FilterState
    area: Area | None = None
    tuning: FilterTuning = field(default_factory=FilterTuning)
    particle: ParticleTuning = field(default_factory=ParticleTuning)

    # --- (re)starts ---------------------------------------------------------------------

    def set_pose(self, pose: list[float], heading: float | None = None) -> None:
        """Start at a given pose ([x, y] or [x, y, vx, vy]), taken as (almost) exact, with an
        optional heading (rad); an unstated velocity is as uncertain as a first fix's."""
        rng = self._rng()
        n = self.particle.particles
        x, y = (pose[0], pose[1]) if self.area is None else self.area.project(pose[0], pose[1])
        xy = self._draw(rng, (x, y), (_EXACT_VAR, 0.0, _EXACT_VAR), n)
        if len(pose) == 4:
            vel = np.asarray(pose[2:4], dtype=float) + 1e-3 * rng.standard_normal((n, 2))
        else:
            vel = self.config.initial_speed_std * rng.standard_normal((n, 2))
        p = self._particles(xy, vel, rng)
        if heading is not None:
            p[:, H] = heading + _EXACT_HEADING_STD * rng.standard_normal(n)
            p[:, V] = vel[:, 0] * math.cos(heading) + vel[:, 1] * math.sin(heading)
        self._restart(Cloud(p, np.full(n, 1.0 / n), rng, uniform=True))

    def _start(self, z: tuple[float, float] | None, t: float, R: motion.Sym2) -> StepResult:
        """(Re)start around the frame's fix: the first frame, or one after a long silence."""
        if z is None:
            raise NotInitialisedError(
                "no position yet: send a CSI frame or reset the session with a pose"
            )
        self.state.t = t
        rng = self._rng()
        n = self.particle.particles
        vel = self.config.initial_speed_std * rng.standard_normal((n, 2))
        p = self._particles(self._draw(rng, z, R, n), vel, rng)
        cloud = Cloud(p, np.full(n, 1.0 / n), rng, uniform=True)
        return self._restart(cloud)

    def _restart(self, cloud: Cloud) -> StepResult:
        st = self.state
        st.rejections, st.recent_fixes, st.hypotheses, st.left_track = 0, [], [], None
        step = self._answer(cloud, accepted=True, reinitialised=True, d2=None)
        st.cloud = cloud.stored()
        return step

    def _rng(self) -> np.random.Generator:
        cloud = self.state.cloud
        return generator(cloud.rng if cloud is not None else "", self.particle.seed)

    def _draw(
        self, rng: np.random.Generator, mean: tuple[float, float], R: motion.Sym2, n: int
    ) -> np.ndarray:
        """``n`` positions from N(mean, R), inside the area."""
        xy = gaussian(rng, mean, R, n)
        if self.area is not None:
            into(self.area, xy, gaussian(rng, mean, R, n))
        return xy

    def _particles(self, xy: np.ndarray, vel: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Particles at positions ``xy`` with velocities ``vel``, the wheel scale as last
        estimated (or its prior)."""
        known = self.state.wheel_scale
        k, var = (known[0], known[1]) if known else (1.0, self.tuning.scale_prior_var)
        p = empty(len(xy))
        p[:, X : Y + 1] = xy
        p[:, H] = np.arctan2(vel[:, 1], vel[:, 0])
        p[:, V] = np.hypot(vel[:, 0], vel[:, 1])
        p[:, S] = k + math.sqrt(var) * rng.standard_normal(len(xy))
        return p

    # --- one frame ----------------------------------------------------------------------

    def step(
        self,
        z: np.ndarray | None,
        t: float,
        odometry: Odometry | None,
        R: np.ndarray | None,
    ) -> StepResult:
        """Move the cloud to ``t`` (by the odometry when the session has it), then weigh it by
        the fix ``z`` (None: an odometry-only update) with covariance ``R`` (m^2; default the
        session's)."""
        last = self.state.t
        check_order(last, t)
        zv = None if z is None else (float(z[0]), float(z[1]))
        Rz = motion.sym2(self.R if R is None else R)
        dt = 0.0 if last is None else t - last
        stored = self.state.cloud
        if stored is None or not stored.particles or dt > self.config.max_gap_s:
            return self._start(zv, t, Rz)
        self.state.t = t
        cloud = load(stored)
        if odometry is not None:
            cloud.twist = [odometry.v, odometry.omega, odometry.v_var, odometry.omega_var]
        if dt > 0.0:
            self._move(cloud, dt)
        self._confine(cloud)
        if zv is None:
            step = self._answer(cloud, accepted=False, reinitialised=False, d2=None)
            self._renew(cloud, None, Rz)
        else:
            step = self._weigh(cloud, zv, Rz)
            self._renew(cloud, zv, Rz)
        self.state.cloud = cloud.stored()
        return step

    def _move(self, c: Cloud, dt: float) -> None:
        p, n = c.p, len(c.p)
        if c.twist is None:  # constant velocity, white acceleration
            vel = np.stack([p[:, V] * np.cos(p[:, H]), p[:, V] * np.sin(p[:, H])], axis=1)
            a = math.sqrt(self.config.process_noise / dt) * c.rng.standard_normal((n, 2))
            p[:, X : Y + 1] += vel * dt + 0.5 * dt * dt * a
            vel += a * dt
            p[:, H] = np.arctan2(vel[:, 1], vel[:, 0])
            p[:, V] = np.hypot(vel[:, 0], vel[:, 1])
            return
        v, omega, v_var, omega_var = c.twist
        q = self.tuning.odometry_variance_scale
        e = c.rng.standard_normal((n, 3))
        speed = p[:, S] * (v + math.sqrt(q * v_var) * e[:, 0])
        turn = p[:, S] * (omega + math.sqrt(q * omega_var) * e[:, 1]) * dt
        mid = p[:, H] + 0.5 * turn
        step = speed * dt * chord(turn)
        p[:, X] += step * np.cos(mid)
        p[:, Y] += step * np.sin(mid)
        p[:, H] = np.mod(p[:, H] + turn + math.pi, 2.0 * math.pi) - math.pi
        p[:, V] = speed
        p[:, S] += math.sqrt(self.tuning.scale_var * dt) * e[:, 2]

    def _confine(self, c: Cloud) -> None:
        """Weight zero for the particles outside the area; all of them outside (an area
        changed under a stored cloud): projected in."""
        if self.area is None:
            return
        kept = inside(self.area, c.p[:, :2])
        if kept.all():
            return
        w = c.w * kept
        total = float(w.sum())
        if total > 0.0:
            c.w, c.uniform = w / total, False
            return
        for row in c.p:
            row[X], row[Y] = self.area.project(float(row[X]), float(row[Y]))

    def _weigh(self, c: Cloud, z: tuple[float, float], R: motion.Sym2) -> StepResult:
        """The fix's evidence: the weights, the likelihood's averages, the misfit, the answer."""
        mean, pos = position_moments(c.p, c.w)
        spread = (pos[0][0] + R[0], pos[0][1] + R[1], pos[1][1] + R[2])
        d2 = motion.quadratic_sym(z[0] - mean[0], z[1] - mean[1], spread)
        self.state.fit = [*self.state.fit, fix_misfit(d2, pos, R)][-FIT_FIXES:]
        self.state.fixes += 1
        k = self.tuning.fix_covariance_scale
        if c.twist is not None:
            k = self.tuning.odometry_fix_covariance_scale
        a, b, cc = scaled(k, R)
        dx, dy = c.p[:, X] - z[0], c.p[:, Y] - z[1]
        g = np.exp(-0.5 * (cc * dx * dx - 2.0 * b * dx * dy + a * dy * dy) / (a * cc - b * b))
        like = float(c.w @ g)
        floor = math.exp(-0.5 * self.particle.outlier_chi2)
        w = c.w * (g + floor)
        c.w, c.uniform = w / w.sum(), False
        taken = c.injected > 0 and float(c.w[len(c.w) - c.injected :].sum()) > 0.5
        if c.long <= 0.0:
            c.short = c.long = like
        else:
            c.short += self.particle.short_rate * (like - c.short)
            c.long += self.particle.long_rate * (like - c.long)
        return self._answer(c, accepted=like > floor, reinitialised=taken, d2=d2)

    def _renew(self, c: Cloud, z: tuple[float, float] | None, R: motion.Sym2) -> None:
        """Resample when the weights have degenerated (or a particle left the area), injecting
        particles around the fix ``z`` when the likelihood's short average has fallen."""
        n, m = len(c.p), 0
        if z is not None and c.long > 0.0:
            ratio = c.short / (self.particle.inject_below * c.long)
            m = round(n * min(self.particle.max_injected, max(0.0, 1.0 - ratio)))
        ess = 1.0 / float(c.w @ c.w)
        if m == 0 and ess >= self.particle.resample_ess * n and bool(c.w.all()):
            c.injected = 0
            return
        p = c.p[systematic(c.w, n - m, float(c.rng.random()))]
        if m and z is not None:
            p = np.concatenate([p, self._inject(c.rng, p, z, R, m, c.twist is not None)])
        c.p, c.w, c.injected, c.uniform = np.asfortranarray(p), np.full(n, 1.0 / n), m, True

    def _inject(
        self,
        rng: np.random.Generator,
        survivors: np.ndarray,
        z: tuple[float, float],
        R: motion.Sym2,
        m: int,
        odometry: bool,
    ) -> np.ndarray:
        """``m`` particles around the fix (its own covariance), with the speed and scale of
        survivors; with odometry the heading is unknown after a kidnapping (uniform), without it
        the survivors' velocity goes on."""
        new = survivors[rng.integers(0, len(survivors), m)]
        new[:, X : Y + 1] = self._draw(rng, z, R, m)
        if odometry:
            new[:, H] = rng.uniform(-math.pi, math.pi, m)
        return new

    def _answer(
        self, c: Cloud, accepted: bool, reinitialised: bool, d2: float | None
    ) -> StepResult:
        """The cloud's moments into the state (the constant-velocity layout) and the answer."""
        mean, P = moments(c.p, c.w)
        x = [float(v) for v in mean]
        if self.area is not None:  # a concave area's mean may lie outside it
            x[0], x[1] = self.area.project(x[0], x[1])
        st = self.state
        st.x, st.P, st.model = x, P.tolist(), "constant_velocity"
        scale = None
        if c.twist is not None:
            scale = float(c.w @ c.p[:, S])
            st.wheel_scale = [scale, float(c.w @ (c.p[:, S] - scale) ** 2)]
        return StepResult(
            x=np.array(x),
            P=P,
            accepted=accepted,
            reinitialised=reinitialised,
            mahalanobis2=d2,
            heading=None
            if c.twist is None
            else agreed_heading(c.p, c.w, self.tuning.heading_resolved_var),
            wheel_scale=scale,
            fixes_outside=outside_share(st.fit),
            cloud=points(c.p, c.w, self.particle.cloud_points),
        )
