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
(``StepResult.reverted``). ``--tuning NAME=VALUE`` sets a field of ``FilterTuning``,
``AdaptiveTuning`` or ``KalmanConfig``; the fixes are computed once per seed (``--cache DIR``
keeps them between runs).

Held out: the filters' constants are chosen on the ``--tune-seeds`` and judged on the
``--test-seeds``, which no choice saw. For each ``--modes`` entry (``paper`` always runs, the
reference) and each set of seeds it prints the issue's figures: CSI only, the share of cells at
or below min(raw, ``paper``); with odometry, the share at or below 0.5 x raw; the TC3 runs
recovered and re-localised within 2 s. ``--out FILE`` writes them, with the seeds of each set
and the provenance block, as JSON.

    .venv/bin/python benchmarks/replay_grid.py --models models --modes tuned adaptive
    .venv/bin/python benchmarks/replay_grid.py --test-seeds --tuning correlation_s=0.8
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from csi.bundle import CORRELATION_OUTPUT_NAME, UNCERTAINTY_OUTPUT_NAME, stated_covariance
from csi.features import convert_layout
from csi.noise import NOISE_LEVELS
from csi.paper import CASES
from loadtest.provenance import write_result
from model_export.bundle.export import ort_predict, ort_session
from service.tracking.area import Area
from service.tracking.config import AdaptiveTuning, FilterTuning, KalmanConfig
from service.tracking.filter import TrackFilter
from service.tracking.state import Odometry
from simulator_client.csi_source import RouteFrames, open_source
from simulator_client.experiment import ExperimentConfig, arena_polygon, make_frames
from simulator_client.records import RunKey, RunRecord
from simulator_client.route import simulate, wheel_odometry
from simulator_client.scores import recovered_within, summarise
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


Cell = tuple[str, str, int]  # case, noise level, antennas


class Bundle:
    """One bundle's ONNX graph, as the service runs it: positions, stds and correlations."""

    def __init__(self, path: Path) -> None:
        self.session = ort_session(path / "model.onnx", threads=0)
        manifest = json.loads((path / "manifest.json").read_text())
        self.layout, self.correlated = (
            manifest["feature_layout"],
            manifest.get("correlation_output"),
        )

    def fixes(self, frames: RouteFrames) -> Fixes:
        x = convert_layout(frames.features, "polar", self.layout)
        raw = ort_predict(self.session, x) / 1000.0
        std = ort_predict(self.session, x, output=UNCERTAINTY_OUTPUT_NAME) / 1000.0
        corr = None
        if self.correlated:
            corr = ort_predict(self.session, x, output=CORRELATION_OUTPUT_NAME)[:, 0]
        return Fixes(frames.t_s, frames.xy_m, raw, std, corr)


def grid_fixes(models: Path, store: Path, seed: int, n: int) -> dict[Cell, Fixes]:
    """The fixes of every cell of ``n`` antennas for one seed, as ``hynn simulate --seed SEED``
    would get them."""
    setup = open_source("channel", store, "ULA", seed)
    config = ExperimentConfig(seed=seed)
    bundle = Bundle(models / f"ula-{n}")
    out = {}
    for case in CASES:
        route = simulate(case)
        for noise in NOISE_LEVELS:
            frames = make_frames(route, setup.source, config, n, noise, setup.noise)
            out[case, noise, n] = bundle.fixes(frames)
    return out


_FIELDS = ("t", "true", "raw", "std", "corr")


def cached_fixes(
    models: Path, store: Path, seed: int, antennas: tuple[int, ...], cache: Path | None
) -> dict[Cell, Fixes]:
    """:func:`grid_fixes` of each antenna count, kept in ``cache`` (one ``.npz`` per bundles'
    folder, seed and antenna count)."""
    out: dict[Cell, Fixes] = {}
    for n in antennas:
        path = None if cache is None else cache / f"{models.resolve().name}-seed{seed}-{n}.npz"
        if path is not None and path.is_file():
            with np.load(path) as data:
                for key in sorted({k.rsplit("|", 1)[0] for k in data.files}):
                    case, noise = key.split("|")
                    t, true, raw, std, corr = (data[f"{key}|{f}"] for f in _FIELDS)
                    out[case, noise, n] = Fixes(t, true, raw, std, corr if corr.size else None)
            continue
        fixes = grid_fixes(models, store, seed, n)
        out.update(fixes)
        if path is not None:
            path.parent.mkdir(parents=True, exist_ok=True)
            flat = {}
            for (case, noise, _), fx in fixes.items():
                corr = np.zeros(0) if fx.corr is None else fx.corr
                values = (fx.t_s, fx.true_xy_m, fx.raw_xy_m, fx.std_m, corr)
                for name, value in zip(_FIELDS, values, strict=True):
                    flat[f"{case}|{noise}|{name}"] = value
            np.savez(path, **flat)  # type: ignore[arg-type]
    return dict(sorted(out.items(), key=lambda kv: _cell_order(kv[0])))


def _cell_order(cell: Cell) -> tuple[int, int, int]:
    case, noise, n = cell
    return ANTENNAS.index(n), CASES.index(case), list(NOISE_LEVELS).index(noise)


@dataclasses.dataclass(frozen=True)
class Tunings:
    """The fixed choices of the tuned and the adaptive filter a replay runs with."""

    filter: FilterTuning = dataclasses.field(default_factory=FilterTuning)
    adaptive: AdaptiveTuning = dataclasses.field(default_factory=AdaptiveTuning)


@dataclasses.dataclass(frozen=True)
class Replayed:
    """One run through the filter: per frame, the filtered position (m), whether the filter
    re-localised there, whether it went back to the track a re-localisation left, and an
    accepted fix's normalised innovation squared (NaN where none): ``StepResult.fix_nis`` (the
    service's health figure) and ``mahalanobis2`` (the same, re-localisations included)."""

    xy_m: np.ndarray  # [F, 2]
    reinitialised: np.ndarray  # [F] bool
    reverted: np.ndarray  # [F] bool
    fix_nis: np.ndarray  # [F]
    mahalanobis2: np.ndarray  # [F]


def replay(
    fixes: Fixes,
    case_name: str,
    n_antennas: int,
    seed: int,
    r_m2: np.ndarray,
    config: KalmanConfig,
    tunings: Tunings,
    odometry: bool,
) -> Replayed:
    """One run through the filter, with or without the wheel odometry."""
    route, case = simulate(case_name), load_case(case_name)
    area = Area(tuple(arena_polygon(case)))
    f = TrackFilter(config, r_m2, area=area, tuning=tunings.filter, adaptation=tunings.adaptive)
    f.set_pose([case.start.x, case.start.y], heading=case.start.yaw if odometry else None)
    frame_at = {int(k): i for i, k in enumerate(np.rint(fixes.t_s / route.dt).astype(int))}
    rng = np.random.default_rng([seed, CASES.index(case_name), n_antennas, 99])  # as the grid
    track = wheel_odometry(route, rng)
    n = len(fixes.t_s)
    flags, nan = np.zeros(n, dtype=bool), np.full(n, np.nan)
    out = Replayed(np.full((n, 2), np.nan), flags, flags.copy(), nan, nan.copy())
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
        if step.fix_nis is not None:
            out.fix_nis[i] = step.fix_nis
        if step.accepted and step.mahalanobis2 is not None:
            out.mahalanobis2[i] = step.mahalanobis2
    return out


MODES = ("paper", "tuned", "mcl", "adaptive")
#: The issue's held-out figures are judged at 2 s after the kidnapping.
RECOVERY_LIMIT_S = 2.0


def _seconds(value: float | None) -> str:
    return "never" if value is None else f"{value:.2f} s"


def parse_tuning(pairs: list[str]) -> tuple[KalmanConfig, Tunings]:
    """``NAME=VALUE`` pairs onto the simulator's KalmanConfig and the default tunings."""
    objs: dict[str, Any] = {
        "config": KalmanConfig(initial_speed_std=INITIAL_SPEED_STD),
        "filter": FilterTuning(),
        "adaptive": AdaptiveTuning(),
    }
    for pair in pairs:
        name, _, value = pair.partition("=")
        for which, obj in objs.items():
            if name in {f.name for f in dataclasses.fields(obj)}:
                kind = int if isinstance(getattr(obj, name), int) else float
                try:
                    kind(value)
                except ValueError:
                    raise SystemExit(f"--tuning {pair!r}: {name} takes a number") from None
                objs[which] = dataclasses.replace(obj, **{name: kind(value)})
                break
        else:
            raise SystemExit(f"no field {name!r} in FilterTuning, AdaptiveTuning or KalmanConfig")
    return objs["config"], Tunings(objs["filter"], objs["adaptive"])


def run_option(
    fixes: dict[Cell, Fixes],
    seed: int,
    r_m2: dict[int, np.ndarray],
    config: KalmanConfig,
    tunings: Tunings,
    option: str,
) -> tuple[list[RunRecord], list[str]]:
    """Every cell of one seed through one option (``MODE`` or ``MODE+odometry``): the runs and
    a line per re-localisation taken back."""
    mode, _, with_odometry = option.partition("+")
    config = dataclasses.replace(config, mode=mode)  # type: ignore[arg-type]
    records, reverts = [], []
    for (case, noise, n), fx in fixes.items():
        run = replay(fx, case, n, seed, r_m2[n], config, tunings, bool(with_odometry))
        reverts += [f"{case} {noise} {n} antennas: taken back at {t:.2f} s"
                    for t in fx.t_s[run.reverted]]  # fmt: skip
        empty = np.zeros(len(fx.t_s))
        records.append(RunRecord(RunKey(case, noise, n, option), fx.t_s, fx.true_xy_m,
                                 fx.raw_xy_m, run.xy_m, empty.astype(np.int8),
                                 run.reinitialised, empty, empty,
                                 kidnap_t_s=load_case(case).kidnap_t_s))  # fmt: skip
    return records, reverts


def figures(records: list[RunRecord], paper: list[RunRecord]) -> dict[str, Any]:
    """One option's figures over its runs: the cells at or below min(raw, ``paper``) (CSI
    only) or 0.5 x raw (with odometry), the TC3 runs recovered and re-localised within 2 s,
    the mean ratio to raw, and a line per miss."""
    paper_mm = {_cell(r.key): summarise(r).mean_mm for r in paper}
    ok, misses, ratios = 0, [], []
    recovered = relocalised = kidnapped = 0
    for r in records:
        s, raw = summarise(r), float(r.errors_mm("raw").mean())
        odometry = r.key.kalman.endswith("odometry")
        bar = 0.5 * raw if odometry else min(raw, paper_mm[_cell(r.key)])
        ratios.append(s.mean_mm / raw)
        where = f"{r.key.case} {r.key.noise} {r.key.n_antennas} antennas"
        if s.mean_mm <= bar:
            ok += 1
        else:
            misses.append(f"{where}: {s.mean_mm:.1f} mm vs bar {bar:.1f} mm (raw {raw:.1f})")
        if r.kidnap_t_s is not None:
            kidnapped += 1
            back = recovered_within(s.recovery_s, RECOVERY_LIMIT_S)
            found = recovered_within(s.relocalisation_s, RECOVERY_LIMIT_S)
            recovered, relocalised = recovered + back, relocalised + found
            if not (back and found):
                misses.append(
                    f"{where}: recovery {_seconds(s.recovery_s)}, "
                    f"re-localisation {_seconds(s.relocalisation_s)}"
                )
    return {
        "bar": "0.5 x raw" if records[0].key.kalman.endswith("odometry") else "min(raw, paper)",
        "cells": len(records),
        "at_or_below_bar": ok,
        "share_at_or_below_bar": ok / len(records),
        "tc3_runs": kidnapped,
        "tc3_recovered_2s": recovered,
        "tc3_relocalised_2s": relocalised,
        "mean_ratio_to_raw": float(np.mean(ratios)),
        "misses": misses,
    }


def _cell(key: RunKey) -> Cell:
    return key.case, key.noise, key.n_antennas


def options_of(modes: list[str]) -> list[str]:
    """``paper`` first (the reference), then each mode CSI only and with odometry."""
    out = ["paper"]
    for mode in modes:
        if mode != "paper":
            out += [mode, f"{mode}+odometry"]
    return out


def fix_covariances(models: Path, antennas: tuple[int, ...]) -> dict[int, np.ndarray]:
    """Each bundle's validation error covariance (m^2): the session's default fix R."""
    missing = [n for n in antennas if not (models / f"ula-{n}" / "manifest.json").is_file()]
    if missing:
        raise SystemExit(f"no bundle for {missing} antennas in {models} (hynn train)")
    out = {}
    for n in antennas:
        manifest = json.loads((models / f"ula-{n}" / "manifest.json").read_text())
        out[n] = np.asarray(manifest["validation_error_covariance_mm2"]) / 1e6
    return out


def main() -> None:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--models", type=Path, default=Path("models"), help="bundles (ula-N/)")
    p.add_argument("--store", type=Path, default=Path("data/ula-20mm"))
    p.add_argument("--tune-seeds", type=int, nargs="*", default=[0, 1, 2, 3, 4])
    p.add_argument("--test-seeds", type=int, nargs="*", default=[5, 6, 7, 8, 9])
    p.add_argument("--modes", nargs="+", choices=MODES, default=["tuned"])
    p.add_argument("--antennas", type=int, nargs="+", choices=ANTENNAS, default=list(ANTENNAS))
    p.add_argument("--tuning", nargs="*", default=[], metavar="NAME=VALUE")
    p.add_argument("--cache", type=Path, help="keep each seed's fixes here (.npz)")
    p.add_argument("--out", type=Path, help="write the figures, with provenance, as JSON")
    p.add_argument("--verbose", action="store_true", help="print every miss")
    args = p.parse_args()
    if set(args.tune_seeds) & set(args.test_seeds):
        raise SystemExit("a seed cannot both tune and test")
    config, tunings = parse_tuning(args.tuning)
    antennas = tuple(sorted(args.antennas))
    r_m2 = fix_covariances(args.models, antennas)
    options = options_of(args.modes)
    sets = {"tune": args.tune_seeds, "test": args.test_seeds}
    runs: dict[str, dict[str, list[RunRecord]]] = {k: {o: [] for o in options} for k in sets}
    for which, seeds in sets.items():
        for seed in seeds:
            started = time.perf_counter()
            fixes = cached_fixes(args.models, args.store, seed, antennas, args.cache)
            print(f"{which} seed {seed}: fixes {time.perf_counter() - started:.0f} s", flush=True)
            for option in options:
                started = time.perf_counter()
                records, reverts = run_option(fixes, seed, r_m2, config, tunings, option)
                runs[which][option] += records
                fig = figures(records, runs[which]["paper"][-len(records) :])
                print(
                    f"  {option:18s} {fig['at_or_below_bar']:2d}/{fig['cells']} at or below "
                    f"{fig['bar']}, TC3 {fig['tc3_recovered_2s']}/{fig['tc3_runs']} recovered "
                    f"and {fig['tc3_relocalised_2s']} re-localised within 2 s, mean ratio "
                    f"{fig['mean_ratio_to_raw']:.3f}, {len(reverts)} taken back "
                    f"({time.perf_counter() - started:.1f} s)",
                    flush=True,
                )
                for line in fig["misses"] + reverts if args.verbose else []:
                    print(f"      {line}")
    report: dict[str, Any] = {"tune_seeds": args.tune_seeds, "test_seeds": args.test_seeds}
    report["antennas"] = list(antennas)
    report["tuning"] = args.tuning
    for which, seeds in sets.items():
        if not seeds:
            continue
        print(f"\n{which} seeds {' '.join(map(str, seeds))}:")
        report[which] = {}
        for option in options:
            fig = figures(runs[which][option], runs[which]["paper"])
            report[which][option] = fig
            print(
                f"  {option:18s} {fig['share_at_or_below_bar']:6.1%} of {fig['cells']} cells at "
                f"or below {fig['bar']}; TC3 {fig['tc3_recovered_2s']}/{fig['tc3_runs']} "
                f"recovered, {fig['tc3_relocalised_2s']}/{fig['tc3_runs']} re-localised within "
                f"2 s; mean ratio {fig['mean_ratio_to_raw']:.3f}"
            )
    write_result(args.out, report, sys.argv)


if __name__ == "__main__":
    main()
