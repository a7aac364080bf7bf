"""The experiment grid: test case x blockage x noise level x antenna count x Kalman option.

For each (case, antennas) the clean frames are made once and each noise level draws its own
noise from a generator seeded by (seed, case, antennas, noise), so every Kalman option sees the
very same frames (common random numbers: the filters are compared on equal terms). With
odometry the tuned filter runs once more (option ``tuned+odometry``) on the same frames, the
robot posting its wheel odometry at every simulator step: with each frame, and as an
odometry-only update between frames. A blockage (:mod:`simulator_client.blockage`) runs on the
same seeds as none, so its frames differ from those only where something stands in the room;
a case runs the blockages its world has. Every frame is recorded
(:mod:`simulator_client.records`).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from csi.noise import NOISE_LEVELS, PolarNoise
from csi.paper import ANTENNA_COUNTS, CASES
from simulator_client.blockage import blocker_sets
from simulator_client.client import KalmanSpec, LocateClient
from simulator_client.csi_source import (
    CsiSource,
    RouteFrames,
    frame_steps,
    rate_for,
    route_frames,
)
from simulator_client.grid_options import BLOCKAGES, GRID_KALMAN
from simulator_client.messages import Estimate, Twist
from simulator_client.records import WITH_ODOMETRY, RunKey, RunRecord
from simulator_client.route import OdometryTrack, Route, simulate, wheel_odometry
from simulator_client.world import Case, load_case

#: The options odometry changes (the raw estimate and the paper's filter ignore it).
ODOMETRY_OPTIONS = ("tuned", "mcl")

#: Builds the noise model of one (antennas, level), e.g. fitted on the training store.
NoiseFactory = Callable[[int, str], PolarNoise | None]


@dataclass(frozen=True)
class ExperimentConfig:
    cases: Sequence[str] = CASES
    noise_levels: Sequence[str] = tuple(NOISE_LEVELS)
    antennas: Sequence[int] = ANTENNA_COUNTS
    kalman: Sequence[str] = GRID_KALMAN
    #: ``"paper"`` (5/4/4/3 frames/s), ``"every"`` step, or frames/s.
    rate: str | float = "paper"
    seed: int = 0
    array: str = "ULA"
    #: Give the filter the true start pose, as the paper's filter had it (P0 = 0 on position).
    initial_pose: bool = True
    kalman_overrides: dict[str, KalmanSpec] = field(default_factory=dict)
    #: Run without odometry (False), with it (True), or both.
    odometry: Sequence[bool] = (False,)
    #: Tell the filters the area the robot moves in (the arena's free floor).
    area: bool = True
    #: Stream each run at this multiple of real time (1: as the robot drove it), so that the
    #: live map shows the robots moving; None: as fast as the service answers.
    pace: float | None = None
    #: Blockage options (:data:`simulator_client.blockage.BLOCKAGES`); each case runs those
    #: its world has.
    blockage: Sequence[str] = ("none",)

    def __post_init__(self) -> None:
        for name in self.cases:
            load_case(name)
        for b in self.blockage:
            if b not in BLOCKAGES:
                raise ValueError(f"unknown blockage {b!r}; expected some of {list(BLOCKAGES)}")
        if self.blockage and not self.run_keys():
            raise ValueError(f"none of the cases {list(self.cases)} has {list(self.blockage)}")
        for level in self.noise_levels:
            if level not in NOISE_LEVELS:
                raise ValueError(f"unknown noise level {level!r}; expected {list(NOISE_LEVELS)}")
        for k in self.kalman:
            KalmanSpec.named(k)
        if self.pace is not None and not self.pace > 0:
            raise ValueError(f"pace must be positive, got {self.pace}")
        if not self.odometry or not set(self.odometry) <= {True, False}:
            raise ValueError(f"odometry must be some of (False, True), got {self.odometry}")
        for n in self.antennas:
            rate_for(n, self.rate)

    def options(self) -> list[str]:
        """The Kalman options of every cell: those asked for, and with odometry."""
        out = list(self.kalman) if False in self.odometry else []
        if True in self.odometry:
            out += [k + WITH_ODOMETRY for k in self.kalman if k in ODOMETRY_OPTIONS]
        return out

    def run_keys(self) -> list[RunKey]:
        return [
            RunKey(load_case(c).name, noise, n, k, b)
            for c in self.cases
            for b in self.blockage
            if b in load_case(c).blockages
            for n in self.antennas
            for noise in self.noise_levels
            for k in self.options()
        ]

    def total_frames(self) -> int:
        """Frames the whole grid will post (for a progress bar)."""
        routes = {c: simulate(c) for c in {k.case for k in self.run_keys()}}
        return sum(
            len(frame_steps(routes[k.case], rate_for(k.n_antennas, self.rate)))
            for k in self.run_keys()
        )

    def kalman_spec(self, name: str) -> KalmanSpec:
        base = name.removesuffix(WITH_ODOMETRY)
        return self.kalman_overrides.get(base) or KalmanSpec.named(base)


def make_frames(
    route: Route,
    source: CsiSource,
    config: ExperimentConfig,
    n_antennas: int,
    noise: str,
    noise_factory: NoiseFactory,
    blockage: str = "none",
) -> RouteFrames:
    """The frames of one (case, antennas, noise[, blockage]): seeded so that they are
    reproducible, the same seeds for every blockage."""
    case_index = CASES.index(route.case)
    noise_index = list(NOISE_LEVELS).index(noise)
    events = load_case(route.case).blockage
    sets = blocker_sets(events, blockage, route.t_s, route.xy_m, source.array)
    return route_frames(
        route,
        source,
        n_antennas,
        noise_factory(n_antennas, noise),
        rate_for(n_antennas, config.rate),
        rng=np.random.default_rng([config.seed, case_index, n_antennas]),
        noise_rng=np.random.default_rng([config.seed, case_index, n_antennas, 1 + noise_index]),
        blockers=None if blockage == "none" else sets,
    )


def run_frames(
    client: LocateClient,
    frames: RouteFrames,
    key: RunKey,
    spec: KalmanSpec,
    *,
    array: str = "ULA",
    initial_pose: tuple[float, float] | None = None,
    initial_yaw: float | None = None,
    kidnap_t_s: float | None = None,
    area: list[tuple[float, float]] | None = None,
    odometry: OdometryTrack | None = None,
    pace: float | None = None,
) -> RunRecord:
    """Stream one run's frames through a fresh session, in timestamp order (at ``pace`` times
    real time when given).

    With ``odometry`` (one twist per simulator step) every step posts its twist: with the
    frame when the step has one, else alone.
    """
    session = client.create_session(
        frames.n_antennas,
        spec,
        array=array,
        initial_pose=initial_pose,
        initial_yaw=initial_yaw,
        area=area,
    )
    answers = _Answers(len(frames))
    frame_of_step = {int(k): i for i, k in enumerate(frames.steps)}
    steps = range(len(odometry)) if odometry is not None else frames.steps
    started = time.monotonic()
    try:
        for k in steps:
            twist = None if odometry is None else _twist(odometry, int(k))
            i = frame_of_step.get(int(k))
            if pace is not None:  # the step's time on the route, played at pace x real time
                t = odometry.t_s[k] if odometry is not None else frames.t_s[frame_of_step[int(k)]]
                time.sleep(max(0.0, started + float(t) / pace - time.monotonic()))
            if i is None:
                assert odometry is not None and twist is not None
                client.odometry(session, float(odometry.t_s[k]), twist)
                continue
            answers.put(i, client.locate(frames.features[i], float(frames.t_s[i]), session, twist))
    finally:
        client.delete_session(session)
    return answers.record(key, frames, kidnap_t_s, odometry)


class _Answers:
    """A run's answers, frame by frame; NaN (accepted: -1) where the service gave none."""

    def __init__(self, n: int) -> None:
        self.raw = np.empty((n, 2))
        self.raw_std = np.full((n, 2), np.nan)
        self.raw_corr = np.full(n, np.nan)
        self.cov = np.full((n, 2, 2), np.nan)
        self.heading = np.full(n, np.nan)
        self.scale = np.full(n, np.nan)
        self.filt = np.full((n, 2), np.nan)
        self.accepted = np.full(n, -1, dtype=np.int8)
        self.reinit = np.zeros(n, dtype=bool)
        self.misfit = np.full(n, -1, dtype=np.int8)
        self.server = np.empty(n)
        self.rtt = np.empty(n)

    def put(self, i: int, est: Estimate) -> None:
        self.raw[i] = est.raw_xy
        if est.raw_std is not None:
            self.raw_std[i] = est.raw_std
        if est.raw_corr is not None:
            self.raw_corr[i] = est.raw_corr
        if est.filtered is not None:
            self.filt[i] = est.filtered[:2]
        if est.covariance is not None:
            self.cov[i] = est.covariance
        if est.heading is not None:
            self.heading[i] = est.heading
        if est.wheel_scale is not None:
            self.scale[i] = est.wheel_scale
        if est.accepted is not None:
            self.accepted[i] = int(est.accepted)
        self.reinit[i] = est.reinitialised
        if est.misfit is not None:
            self.misfit[i] = int(est.misfit)
        self.server[i], self.rtt[i] = est.server_latency_ms, est.round_trip_ms

    def record(
        self,
        key: RunKey,
        frames: RouteFrames,
        kidnap_t_s: float | None,
        odometry: OdometryTrack | None,
    ) -> RunRecord:
        return RunRecord(
            key=key,
            t_s=frames.t_s.copy(),
            true_xy_m=frames.xy_m.copy(),
            raw_xy_m=self.raw,
            filtered_xy_m=self.filt,
            accepted=self.accepted,
            reinitialised=self.reinit,
            server_latency_ms=self.server,
            round_trip_ms=self.rtt,
            kidnap_t_s=kidnap_t_s,
            raw_std_m=self.raw_std,
            raw_corr=self.raw_corr,
            covariance_m2=self.cov,
            heading_rad=self.heading,
            wheel_scale=self.scale,
            misfit=self.misfit,
            twists=odometry,
            blocked=frames.blocked,
        )


def _twist(track: OdometryTrack, k: int) -> Twist:
    return Twist(
        float(track.v_m_s[k]),
        float(track.omega_rad_s[k]),
        float(track.v_var[k]),
        float(track.omega_var[k]),
    )


def arena_polygon(case: Case) -> list[tuple[float, float]]:
    """The free floor inside the walls, as the area a session is told."""
    (x0, x1), (y0, y1) = case.arena.free_x, case.arena.free_y
    return [(x0, y0), (x1, y0), (x1, y1), (x0, y1)]


def run_experiment(
    client: LocateClient,
    config: ExperimentConfig,
    source: CsiSource,
    noise_factory: NoiseFactory,
    progress: Callable[[RunKey, int], None] | None = None,
) -> list[RunRecord]:
    """Run the whole grid; ``progress(key, frames)`` is called after each run."""
    routes = {name: simulate(name) for name in {k.case for k in config.run_keys()}}
    frames_cache: dict[tuple[str, str, int, str], RouteFrames] = {}
    records = []
    for key in config.run_keys():
        route, case = routes[key.case], load_case(key.case)
        fk = (key.case, key.blockage, key.n_antennas, key.noise)
        if fk not in frames_cache:
            frames_cache.clear()  # grid order: all Kalman options of a cell run back to back
            frames_cache[fk] = make_frames(
                route, source, config, key.n_antennas, key.noise, noise_factory, key.blockage
            )
        frames = frames_cache[fk]
        start = (case.start.x, case.start.y) if config.initial_pose else None
        with_odometry = key.kalman.endswith(WITH_ODOMETRY)
        odometry = None
        if with_odometry:
            rng = np.random.default_rng([config.seed, CASES.index(key.case), key.n_antennas, 99])
            odometry = wheel_odometry(route, rng)
        filtered = key.kalman != "off"
        record = run_frames(
            client,
            frames,
            key,
            config.kalman_spec(key.kalman),
            array=config.array,
            initial_pose=start if filtered else None,
            initial_yaw=case.start.yaw if with_odometry and start is not None else None,
            kidnap_t_s=case.kidnap_t_s,
            area=arena_polygon(case) if filtered and config.area else None,
            odometry=odometry,
            pace=config.pace,
        )
        record.true_yaw_rad = route.yaw_rad[frames.steps]
        records.append(record)
        if progress:
            progress(key, len(frames))
    return records
