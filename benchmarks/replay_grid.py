"""The experiment grid's tracking filters replayed offline, to compare filter tunings in seconds.

``hynn simulate`` streams every run over HTTP (minutes for the 48 cells on two cores); the
filter's part of it is deterministic, so this replays it without the service: the frames are made
as the experiment makes them (``simulator_client.experiment.make_frames``, the same seeds), each
bundle's ONNX graph gives the fixes and their per-frame stds and correlations (the fix's R, as the
service takes it: ``csi.bundle.stated_covariance``), the wheel odometry is drawn as the experiment
draws it, and each run goes through ``service.tracking.filter.TrackFilter`` the way a session does
(the true start pose, and heading with odometry; the arena as its area; the simulator's start speed
std). The errors and recovery times are those of the grid run over HTTP with the same bundles and
seed, to the printed digit; it also prints each re-localisation that a filter took back
(``StepResult.reverted``). ``--tuning NAME=VALUE`` sets a field of ``FilterTuning`` or
``KalmanConfig``; the fixes are computed once per seed and reused.

    .venv/bin/python benchmarks/replay_grid.py --models models --seeds 0 1
    .venv/bin/python benchmarks/replay_grid.py --tuning odometry_fix_covariance_scale=8
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import numpy as np

from csi.bundle import CORRELATION_OUTPUT_NAME, UNCERTAINTY_OUTPUT_NAME, stated_covariance
from csi.features import convert_layout
from csi.noise import NOISE_LEVELS
from csi.paper import CASES
from model_export.bundle.export import ort_predict, ort_session
from service.tracking.area import Area
from service.tracking.config import FilterTuning, KalmanConfig
from service.tracking.filter import TrackFilter
from service.tracking.state import Odometry
from simulator_client.csi_source import open_source
from simulator_client.experiment import ExperimentConfig, arena_polygon, make_frames
from simulator_client.records import RunKey, RunRecord
from simulator_client.route import simulate, wheel_odometry
from simulator_client.scores import recovered_within, summarise, tuned_vs_raw
from simulator_client.world import load_case

ANTENNAS = (8, 16, 32, 64)
#: ``hynn simulate --initial-speed-std``'s default: the robot starts at rest.
INITIAL_SPEED_STD = 0.1


@dataclasses.dataclass(frozen=True)
class Fixes:
    """One run's frames: times (s), truth, the bundle's estimates and stds (m), and the
    correlation of each estimate's x and y errors (None: a bundle without it)."""

    t_s: np.ndarray
    true_xy_m: np.ndarray
    raw_xy_m: np.ndarray
    std_m: np.ndarray
    corr: np.ndarray | None = None

    def fix_covariance_m2(self, i: int) -> np.ndarray:
        return stated_covariance(self.std_m[i], None if self.corr is None else self.corr[i])


def grid_fixes(models: Path, store: Path, seed: int) -> dict[tuple[str, str, int], Fixes]:
    """Every cell's fixes for one seed, as ``hynn simulate --seed SEED`` would get them."""
    setup = open_source("channel", store, "ULA", seed)
    config = ExperimentConfig(seed=seed)
    out = {}
    for n in ANTENNAS:
        session = ort_session(models / f"ula-{n}" / "model.onnx", threads=0)
        manifest = json.loads((models / f"ula-{n}" / "manifest.json").read_text())
        layout, correlated = manifest["feature_layout"], manifest.get("correlation_output")
        for case in CASES:
            route = simulate(case)
            for noise in NOISE_LEVELS:
                frames = make_frames(route, setup.source, config, n, noise, setup.noise)
                x = convert_layout(frames.features, "polar", layout)
                raw = ort_predict(session, x) / 1000.0
                std = ort_predict(session, x, output=UNCERTAINTY_OUTPUT_NAME) / 1000.0
                corr = None
                if correlated:
                    corr = ort_predict(session, x, output=CORRELATION_OUTPUT_NAME)[:, 0]
                out[case, noise, n] = Fixes(frames.t_s, frames.xy_m, raw, std, corr)
    return out


@dataclasses.dataclass(frozen=True)
class Replayed:
    """One run through the filter: per frame, the filtered position (m), whether the filter
    re-localised there and whether it went back to the track a re-localisation left."""

    xy_m: np.ndarray  # [F, 2]
    reinitialised: np.ndarray  # [F] bool
    reverted: np.ndarray  # [F] bool


def replay(
    fixes: Fixes,
    case_name: str,
    n_antennas: int,
    seed: int,
    r_m2: np.ndarray,
    config: KalmanConfig,
    tuning: FilterTuning,
    odometry: bool,
) -> Replayed:
    """One run through the filter, with or without the wheel odometry."""
    route, case = simulate(case_name), load_case(case_name)
    area = Area(tuple(arena_polygon(case)))
    f = TrackFilter(config, r_m2, area=area, tuning=tuning)
    f.set_pose([case.start.x, case.start.y], heading=case.start.yaw if odometry else None)
    frame_at = {int(k): i for i, k in enumerate(np.rint(fixes.t_s / route.dt).astype(int))}
    rng = np.random.default_rng([seed, CASES.index(case_name), n_antennas, 99])  # as the grid
    track = wheel_odometry(route, rng)
    n = len(fixes.t_s)
    out = Replayed(np.full((n, 2), np.nan), np.zeros(n, dtype=bool), np.zeros(n, dtype=bool))
    for k in range(len(track)) if odometry else sorted(frame_at):
        twist = None
        if odometry:
            twist = Odometry(
                float(track.v_m_s[k]),
                float(track.omega_rad_s[k]),
                float(track.v_var[k]),
                float(track.omega_var[k]),
            )
        i = frame_at.get(k)
        if i is None:
            f.step(None, float(track.t_s[k]), twist)
            continue
        step = f.step(fixes.raw_xy_m[i], float(fixes.t_s[i]), twist, fixes.fix_covariance_m2(i))
        out.xy_m[i] = step.x[:2]
        out.reinitialised[i], out.reverted[i] = step.reinitialised, step.reverted
    return out


def _seconds(value: float | None) -> str:
    return "never" if value is None else f"{value:.2f} s"


def parse_tuning(pairs: list[str]) -> tuple[KalmanConfig, FilterTuning]:
    """``NAME=VALUE`` pairs onto the simulator's KalmanConfig and the default FilterTuning."""
    config = KalmanConfig(initial_speed_std=INITIAL_SPEED_STD)
    tuning = FilterTuning()
    for pair in pairs:
        name, _, value = pair.partition("=")
        for obj in (tuning, config):
            fields = {f.name: f for f in dataclasses.fields(obj)}
            if name in fields:
                kind = int if isinstance(getattr(obj, name), int) else float
                try:
                    kind(value)
                except ValueError:
                    raise SystemExit(f"--tuning {pair!r}: {name} takes a number") from None
                if obj is tuning:
                    tuning = dataclasses.replace(tuning, **{name: kind(value)})
                else:
                    config = dataclasses.replace(config, **{name: kind(value)})
                break
        else:
            raise SystemExit(f"no field {name!r} in FilterTuning or KalmanConfig")
    return config, tuning


def main() -> None:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--models", type=Path, default=Path("models"), help="bundles (ula-N/)")
    p.add_argument("--store", type=Path, default=Path("data/ula-20mm"))
    p.add_argument("--seeds", type=int, nargs="+", default=[0])
    p.add_argument("--tuning", nargs="*", default=[], metavar="NAME=VALUE")
    args = p.parse_args()
    config, tuning = parse_tuning(args.tuning)
    missing = [n for n in ANTENNAS if not (args.models / f"ula-{n}" / "manifest.json").is_file()]
    if missing:
        raise SystemExit(f"no bundle for {missing} antennas in {args.models} (hynn train)")
    r_m2 = {
        n: np.asarray(
            json.loads((args.models / f"ula-{n}" / "manifest.json").read_text())[
                "validation_error_covariance_mm2"
            ]
        )
        / 1e6
        for n in ANTENNAS
    }
    for seed in args.seeds:
        print(f"seed {seed}: the bundles' fixes for the 48 cells ...", flush=True)
        started = time.perf_counter()
        fixes = grid_fixes(args.models, args.store, seed)
        made = time.perf_counter() - started
        for option, bound in (("tuned", 1.0), ("tuned+odometry", 0.5)):
            started = time.perf_counter()
            records, reverts = [], []
            for (case, noise, n), fx in fixes.items():
                odometry = option.endswith("odometry")
                run = replay(fx, case, n, seed, r_m2[n], config, tuning, odometry)
                reverts += [(case, noise, n, t) for t in fx.t_s[run.reverted]]
                empty = np.zeros(len(fx.t_s))
                records.append(RunRecord(RunKey(case, noise, n, option), fx.t_s, fx.true_xy_m,
                                         fx.raw_xy_m, run.xy_m, empty.astype(np.int8),
                                         run.reinitialised, empty, empty,
                                         kidnap_t_s=load_case(case).kidnap_t_s))  # fmt: skip
            ok, total, misses = tuned_vs_raw(records, option, bound)
            kidnapped = [(r.key, summarise(r)) for r in records if r.kidnap_t_s is not None]
            recovered = sum(recovered_within(s.recovery_s, 2.0) for _, s in kidnapped)
            found = sum(recovered_within(s.relocalisation_s, 2.0) for _, s in kidnapped)
            ratios = [r.errors_mm().mean() / r.errors_mm("raw").mean() for r in records]
            relocalised = sum(int(r.reinitialised.sum()) for r in records)
            print(
                f"seed {seed} {option:14s}: {ok} of {total} cells at or below {bound} x raw, "
                f"{recovered} of {len(kidnapped)} recovered and {found} re-localised within "
                f"2 s, mean ratio {np.mean(ratios):.3f}; {relocalised} re-localisations, "
                f"{len(reverts)} taken back ({time.perf_counter() - started:.1f} s; "
                f"fixes {made:.0f} s)"
            )
            for miss in misses:
                print(f"    {miss}")
            for case, noise, n, t in reverts:
                print(f"    {case} {noise} {n} antennas: taken back at {t:.2f} s")
            for key, s in kidnapped:
                if not (
                    recovered_within(s.recovery_s, 2.0)
                    and recovered_within(s.relocalisation_s, 2.0)
                ):
                    print(
                        f"    {key.case} {key.noise} {key.n_antennas} antennas: recovery "
                        f"{_seconds(s.recovery_s)}, re-localisation {_seconds(s.relocalisation_s)}"
                    )


if __name__ == "__main__":
    main()
