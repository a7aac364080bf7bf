"""Per-robot tracking filter over the HyNN fixes, with or without wheel odometry.

Four modes (:class:`~service.tracking.config.KalmanConfig`):

- ``tuned`` (ours): without odometry a constant-velocity filter, state ``[x, y, vx, vy]``; from
  the first frame that carries odometry on, a unicycle EKF, state
  ``[x, y, heading, v, omega, scale]``, whose twist (``v``, ``omega``) the odometry measures and
  whose wheel scale the fixes estimate (:mod:`service.tracking.motion`,
  :mod:`service.tracking.unicycle`); while its heading is unknown (after a re-localisation, or
  a start without one) a bank of them at spread headings, weighed by the fixes, until the fixes
  tell the heading (:mod:`service.tracking.heading_bank`). Prediction over the real time
  between frames (``dt`` from the timestamps, so irregular rates are handled). A CSI fix
  corrects the position unless its squared Mahalanobis distance exceeds ``gate_chi2``;
  rejected fixes are kept, and the filter re-localises at them only when ``reinit_after`` of
  them (or, at a rejected fix, the ``2 reinit_after`` fixes up to it, some of which the gate let
  through) agree with each other (:mod:`service.tracking.kidnap`), or at once at a single fix
  beyond ``jump_chi2`` (farther than any fix's error from the truth ever measured). An odometry
  track that re-localised keeps the track it left, dead-reckoned, for a few fixes, and goes
  back to it when they favour it. With an :class:`~service.tracking.area.Area` the filtered
  position never leaves it.
- ``paper``: the filter of Ballesteros-Jerez et al. reproduced (:mod:`service.tracking.paper`).
- ``mcl``: Monte Carlo localisation, a particle filter (:mod:`service.tracking.mcl`).
- ``adaptive``: ``tuned`` weighing fixes as its innovations tell (:mod:`service.tracking.adaptive`).

Each frame rebuilds it from a plain ``FilterState``, so a session lives in any store, any worker.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from service.tracking import adaptive, heading_bank, motion, unicycle
from service.tracking.area import Area
from service.tracking.config import AdaptiveTuning, FilterTuning, KalmanConfig, ParticleTuning
from service.tracking.errors import NotInitialisedError, check_order
from service.tracking.fixes import (
    FIT_FIXES,
    KEPT_FIXES,
    fix_misfit,
    misfit,
    outside_share,
    scaled,
)
from service.tracking.kidnap import (
    follow_left_track,
    kidnapped,
    left_track_scale,
    relocalisation,
    weigh_left_track,
)
from service.tracking.mcl import ParticleFilter
from service.tracking.motion import Mat, Vec
from service.tracking.paper import PAPER_P0, PAPER_R, paper_step
from service.tracking.state import (
    FilterState,
    LeftTrack,
    MotionModel,
    Odometry,
    ParticleState,
    StepResult,
    current_fixes,
    upgrade,
)

#: A constant-velocity track's heading is known once its speed is this many sigmas.
_HEADING_SIGMAS = 2.0


@dataclass
class TrackFilter:
    """The session's filter: timestamps, motion model, gate, re-localisation and area.

    ``R`` is the default covariance of a fix in m^2 (the bundle's validation error covariance);
    :meth:`step` may pass a per-fix one (the bundle's own uncertainty output). ``paper`` mode
    ignores both and uses the paper's ``40 I`` mm^2, and ignores odometry and the area. The
    arithmetic is :mod:`service.tracking.motion`'s, on the state's own lists.
    """

    config: KalmanConfig
    R: np.ndarray
    state: FilterState = field(default_factory=FilterState)
    area: Area | None = None
    tuning: FilterTuning = field(default_factory=FilterTuning)
    particle: ParticleTuning = field(default_factory=ParticleTuning)
    adaptation: AdaptiveTuning = field(default_factory=AdaptiveTuning)

    def __post_init__(self) -> None:
        self.R = PAPER_R if self.paper else np.asarray(self.R, dtype=float)
        if self.paper:
            self.area = None  # the paper's filter knew no area
        upgrade(self.state, self.tuning.scale_prior_var)

    @property
    def paper(self) -> bool:
        return self.config.mode == "paper"

    # --- (re)initialisation -------------------------------------------------------------

    def set_pose(
        self, pose: list[float] | None, t: float | None = None, heading: float | None = None
    ) -> None:
        """Re-initialise (robot_localization's set_pose): at ``pose`` ([x, y] or
        [x, y, vx, vy], with an optional ``heading`` in rad) at time ``t`` (default: the last
        frame's), or at the next fix when ``pose`` is None."""
        cloud = self.state.cloud  # the generator goes on, the particles do not
        self.state = FilterState(
            t=self.state.t if t is None else t,
            wheel_scale=self.state.wheel_scale,
            fit=self.state.fit,
            cloud=None if cloud is None else ParticleState(rng=cloud.rng),
            adaptive=self.state.adaptive,
        )
        if pose is not None and self.config.mode == "mcl":
            self._particles().set_pose([float(v) for v in pose], heading)
        elif pose is not None:
            self._initialise([float(v) for v in pose], exact=True, heading=heading)

    def _initialise(
        self,
        pose: Vec,
        exact: bool = False,
        heading: float | None = None,
        position_cov: motion.Sym2 | None = None,
    ) -> None:
        x = [*pose, 0.0, 0.0, 0.0, 0.0][:4]
        if self.area is not None:
            x[0], x[1] = self.area.project(x[0], x[1])
        if self.paper:
            P = [row[:] for row in PAPER_P0]
        else:
            # A given pose is taken as (almost) exact, a measured one as uncertain as R; the
            # velocity is known only when the pose states it.
            a, b, c = (1e-6, 0.0, 1e-6) if exact else position_cov or motion.sym2(self.R)
            v = 1e-6 if len(pose) == 4 else self.config.initial_speed_std**2
            P = [[a, b, 0.0, 0.0], [b, c, 0.0, 0.0], [0.0, 0.0, v, 0.0], [0.0, 0.0, 0.0, v]]
        self.state.rejections = 0
        self.state.recent_fixes = []
        self.state.hypotheses = []
        self.state.left_track = None
        if not self.paper and heading is not None:
            var = 1e-4  # a given heading
            self._store(*motion.unicycle_from_cv(x, P, heading, var, self._scale()), "unicycle")
        else:
            self._store(x, P, "constant_velocity")

    def _store(self, x: Vec, P: Mat, model: MotionModel) -> None:
        self.state.x, self.state.P, self.state.model = x, P, model
        if model == "unicycle":
            self.state.wheel_scale = [x[motion.SCALE], P[motion.SCALE][motion.SCALE]]

    def _particles(self) -> ParticleFilter:
        return ParticleFilter(
            self.config, self.R, self.state, self.area, self.tuning, self.particle
        )

    def _scale(self) -> tuple[float, float]:
        """The wheel scale (mean, variance) a new unicycle track starts with."""
        known = self.state.wheel_scale
        return (known[0], known[1]) if known else (1.0, self.tuning.scale_prior_var)

    # --- one frame ----------------------------------------------------------------------

    def step(
        self,
        z: np.ndarray | None,
        t: float,
        odometry: Odometry | None = None,
        R: np.ndarray | None = None,
    ) -> StepResult:
        """Predict to ``t``, apply the odometry, then (unless gated out) the fix ``z``.

        ``z`` None is an odometry-only update; ``R`` (m^2) overrides the session's fix
        covariance for this frame.
        """
        if self.config.mode == "mcl":
            return self._particles().step(z, t, odometry, R)
        last = self.state.t
        check_order(last, t)
        zv = None
        if z is not None:
            z2 = np.asarray(z, dtype=float).reshape(2)
            zv = (float(z2[0]), float(z2[1]))
        Rz = motion.sym2(self.R if R is None or self.paper else R)
        dt = 0.0 if last is None else t - last
        if not self.state.initialised or dt > self.config.max_gap_s:
            return self._start(zv, t, Rz)
        self.state.t = t
        assert self.state.x is not None and self.state.P is not None
        x, P = self.state.x, self.state.P
        if self.paper:
            x, P, d2 = paper_step(x, P, last, t, zv, Rz)
            return self._finish(x, P, accepted=zv is not None, reinitialised=False, d2=d2)
        x, P = self._predict(x, P, dt)
        if odometry is not None:
            x, P = self._apply_odometry(x, P, odometry)
        if self.state.left_track is not None:
            q = adaptive.process_noise(self.state, self.config)
            follow_left_track(self.state.left_track, dt, odometry, self.tuning, q)
        if zv is None:
            return self._finish(x, P, accepted=False, reinitialised=False, d2=None)
        return self._correct(x, P, zv, Rz)

    def _start(self, z: tuple[float, float] | None, t: float, R: motion.Sym2) -> StepResult:
        """(Re)start at the frame's fix: the first frame, or one after a long silence."""
        if z is None:
            raise NotInitialisedError(
                "no position yet: send a CSI frame or reset the session with a pose"
            )
        self.state.t = t
        self._initialise(list(z), position_cov=R)
        self.state.recent_fixes = [[0.0, 0.0, *R, 1.0]]
        return self._result(accepted=True, reinitialised=True, d2=None)

    def _correct(self, x: Vec, P: Mat, z: tuple[float, float], R: motion.Sym2) -> StepResult:
        """The fix ``z`` (covariance ``R``) on the predicted track: the left track judged, the
        gate, the fix kept, the kidnapping test, then the update."""
        k, kept = self._misfit_now()
        left = self.state.left_track
        reverted = left is not None and self._judge_left_track(
            left, x, P, z, scaled(max(left_track_scale(left, self.tuning), k), R)
        )
        if reverted:
            assert left is not None
            x, P = left.x, left.P
            k, kept = self._misfit_now()
        d2 = motion.mahalanobis2(x, P, z, R)  # kept unscaled: the misfit's evidence
        accepted = motion.mahalanobis2(x, P, z, scaled(k, R)) <= self.config.gate_chi2
        Ru = scaled(max(self._fix_scale(), k), R)
        fix = [z[0] - x[0], z[1] - x[1], *R, fix_misfit(d2, P, R)]
        self.state.fit = [*self.state.fit, fix[5]][-FIT_FIXES:]
        window = max(KEPT_FIXES, 4 * self.config.reinit_after)
        self.state.recent_fixes = [*kept, fix][-window:]
        self.state.fixes += 1
        self.state.rejections = 0 if accepted else self.state.rejections + 1
        group = self._kidnapping(x, P, z, R, k, kept, accepted)
        if group is not None:
            self._relocalise(x, P, *group)
            return self._result(accepted=True, reinitialised=True, d2=d2, reverted=reverted)
        if accepted:
            if self.config.mode == "adaptive":
                adaptive.observe(self.state, x, P, z, R, self.config, self.adaptation)
            if self.state.hypotheses:
                bank, x, P = heading_bank.weigh(self.state.hypotheses, z, Ru, self.tuning)
                self.state.hypotheses = bank
            else:
                x, P, _, _ = motion.update(x, P, motion.POSITION, z, Ru)
        return self._finish(x, P, accepted=accepted, reinitialised=False, d2=d2, reverted=reverted)

    def _fix_scale(self) -> float:  # the multiple of a fix's covariance the update weighs
        if self.config.mode == "adaptive":
            return adaptive.fix_scale(self.state, self.adaptation)
        if self.state.model == "unicycle":
            return self.tuning.odometry_fix_covariance_scale
        return self.tuning.fix_covariance_scale

    def _misfit_now(self) -> tuple[float, list[list[float]]]:
        """The fixes' misfit ``k`` and the kept fixes.

        The bundle's uncertainty is calibrated on clean CSI; on noisy CSI the fixes err
        several times their stated sigma. How much, the fixes tell while the track held
        (before the current run of rejections, so that a kidnapping's fixes do not count)."""
        kept = current_fixes(self.state)
        held = kept[: len(kept) - min(self.state.rejections, len(kept) - 1)]
        return (misfit(held) if held else 1.0), kept

    def _kidnapping(
        self,
        x: Vec,
        P: Mat,
        z: tuple[float, float],
        R: motion.Sym2,
        k: float,
        kept: list[list[float]],
        accepted: bool,
    ) -> tuple[int, float] | None:
        """The group of newest fixes that shows a kidnapping, as (its size, the misfit it is
        judged with), or None; ``kept`` are the fixes before this one."""
        st, own, gate = self.state, motion.sym2(self.R), self.tuning.kidnap_chi2
        # A fix farther from the track than the model ever erred (measured against the fix's
        # own covariance, as the errors were) need not wait for a second one.
        far = (
            not accepted
            and motion.quadratic_sym(z[0] - x[0], z[1] - x[1], scaled(k, R)) > self.config.jump_chi2
        )
        run = min(st.rejections, len(st.recent_fixes) - 1)
        for m in ((1,) if far else ()) + (self.config.reinit_after,):
            if st.rejections >= m and kidnapped(st.recent_fixes, st.fixes, P, k, m, run, own, gate):
                return m, k
        # Fixes that state large errors may slip through the gate one by one after a
        # kidnapping (each within its own sigmas of the track, their mean far beyond): a wider
        # group, rejected or not, judged with the misfit of the fixes before it (the ones it
        # holds would raise it).
        m = 2 * self.config.reinit_after
        if not accepted and len(kept) >= 2 * m:
            before = misfit(kept[: 1 - m])
            if kidnapped(st.recent_fixes, st.fixes, P, before, m, m, own, gate):
                return m, before
        return None

    def _relocalise(self, x: Vec, P: Mat, m: int, k: float) -> None:
        """Restart where the newest ``m`` fixes put the robot (:func:`relocalisation`).

        The heading went with the pose: a bank of heading hypotheses (or, without odometry,
        the constant-velocity track) finds it again from the fixes that follow. The track left
        (not a bank) is kept aside (:class:`LeftTrack`) for the fixes to judge."""
        left = None if self.state.hypotheses else LeftTrack(x, P, self.state.recent_fixes[:-m])
        recent = self.state.recent_fixes[-m:]
        pose, position_cov, kept = relocalisation(x, recent, k, self.tuning.fix_covariance_scale)
        self._initialise(pose, position_cov=position_cov)
        self.state.recent_fixes = kept
        self.state.left_track = left

    def _judge_left_track(
        self, left: LeftTrack, x: Vec, P: Mat, z: tuple[float, float], R: motion.Sym2
    ) -> bool:
        """Weigh a fix's evidence for the left track against the current one; go back to it
        (True) once the fixes since the re-localisation favour it by ``revert_llr``; forget it
        after ``revert_fixes`` fixes."""
        weigh_left_track(left, x, P, z, R)
        if left.llr > self.tuning.revert_llr:
            self._store(left.x, left.P, "unicycle" if len(left.x) > 4 else "constant_velocity")
            self.state.hypotheses, self.state.recent_fixes = [], left.recent_fixes
            self.state.rejections, self.state.left_track = 0, None
            return True
        if left.fixes >= self.tuning.revert_fixes:
            self.state.left_track = None
        return False

    def _predict(self, x: Vec, P: Mat, dt: float) -> tuple[Vec, Mat]:
        if dt <= 0.0:
            return x, P
        if self.state.hypotheses:
            bank = heading_bank.predict(self.state.hypotheses, dt, self.tuning)
            self.state.hypotheses = bank
            return motion.mixture_moments(bank)
        if self.state.model == "unicycle":
            return unicycle.predict(x, P, dt, self.tuning)
        return motion.cv_predict(x, P, dt, adaptive.process_noise(self.state, self.config))

    def _apply_odometry(self, x: Vec, P: Mat, odom: Odometry) -> tuple[Vec, Mat]:
        """The twist's update of the unicycle. A constant-velocity track becomes one at once
        when its velocity gives the heading (speed beyond 2 sigma), else a bank of heading
        hypotheses (:mod:`service.tracking.heading_bank`)."""
        if self.state.model != "unicycle":
            speed2 = x[2] * x[2] + x[3] * x[3]
            var = (P[2][2] + P[3][3]) / 2
            if speed2 > _HEADING_SIGMAS**2 * var:
                x, P = motion.unicycle_from_cv(x, P, None, var / speed2, self._scale())
            else:
                self.state.hypotheses = heading_bank.start(x, P, odom, self._scale(), self.tuning)
            self.state.model = "unicycle"
        if self.state.hypotheses:
            bank = heading_bank.apply_twist(self.state.hypotheses, odom, self.tuning)
            self.state.hypotheses = bank
            return motion.mixture_moments(bank)
        twist, R = unicycle.twist(odom, self.tuning)
        x, P, _, _ = motion.update(x, P, motion.TWIST, twist, R)
        return x, P

    def _finish(
        self,
        x: Vec,
        P: Mat,
        accepted: bool,
        reinitialised: bool,
        d2: float | None,
        reverted: bool = False,
    ) -> StepResult:
        x = x[:]
        if self.area is not None:
            x[0], x[1] = self.area.project(x[0], x[1])
            for _, xi, _ in self.state.hypotheses:
                xi[0], xi[1] = self.area.project(xi[0], xi[1])
        if self.state.model == "unicycle":
            x[2] = motion.wrap(x[2])
        self._store(x, P, self.state.model)
        return self._result(accepted, reinitialised, d2, reverted)

    def _result(
        self, accepted: bool, reinitialised: bool, d2: float | None, reverted: bool = False
    ) -> StepResult:
        pv = self.state.position_velocity()
        assert pv is not None and self.state.x is not None
        unicycle_model = self.state.model == "unicycle"
        return StepResult(
            x=np.array(pv),
            P=np.array(self.state.P),
            accepted=accepted,
            reinitialised=reinitialised,
            mahalanobis2=d2,
            heading=self.state.x[2] if unicycle_model else None,
            wheel_scale=self.state.x[motion.SCALE] if unicycle_model else None,
            reverted=reverted,
            fix_nis=d2 if accepted and not reinitialised and not self.paper else None,
            fixes_outside=None if self.paper else outside_share(self.state.fit),
        )
