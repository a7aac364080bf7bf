"""``hynn simulate``, ``hynn replay`` and ``hynn route``: argparse only at import time."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

from csi.paper import ANTENNA_COUNTS, CASES, NOISE_LEVELS

if TYPE_CHECKING:
    from simulator_client.client import LocateClient
    from simulator_client.experiment import RunRecord

_HELP = argparse.ArgumentDefaultsHelpFormatter
_NOISE = tuple(NOISE_LEVELS)
_KALMAN = ("off", "paper", "tuned")


def _rate(value: str) -> str | float:
    if value in ("paper", "every"):
        return value
    try:
        rate = float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"rate must be 'paper', 'every' or frames per second, got {value!r}"
        ) from None
    if not rate > 0:
        raise argparse.ArgumentTypeError(f"rate must be positive, got {value}")
    return rate


def _service_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--url", default="http://127.0.0.1:8000", help="base URL of the service")
    key = p.add_mutually_exclusive_group()
    key.add_argument(
        "--api-key",
        default=os.environ.get("HYNN_API_KEY"),
        help="X-API-Key, when the service wants one (else HYNN_API_KEY; a flag shows in the "
        "process list: prefer the variable or --api-key-file)",
    )
    key.add_argument(
        "--api-key-file", type=Path, default=None, help="read the X-API-Key from this file"
    )
    p.add_argument(
        "--encoding",
        choices=("binary", "json"),
        default="binary",
        help="/locate body: raw float32 features or JSON modulus+argument arrays",
    )
    p.add_argument(
        "--transport",
        choices=("http", "ws"),
        default="http",
        help="frames as one HTTP /locate request each, or over one WebSocket (/stream) per "
        "session (binary features either way with ws)",
    )
    p.add_argument("--timeout", type=float, default=30.0, help="HTTP timeout per request, s")
    p.add_argument("--array", default="ULA", choices=("ULA", "URA", "DIS"), help="array")
    p.add_argument(
        "--mcap",
        type=Path,
        default=None,
        metavar="FILE",
        help="also write the run(s) as an MCAP recording of ROS 2 messages (Foxglove)",
    )


def _source_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--csi",
        choices=("channel", "dataset"),
        default="channel",
        help="CSI along the route: the synthetic channel at the exact position (channel) or the "
        "mean of the nine nearest store positions, the paper's procedure (dataset)",
    )
    p.add_argument(
        "--store",
        type=Path,
        default=None,
        help="CSI store: the grid for --csi dataset, and the training data the noise's modulus "
        "range is fitted on (without it, channel frames over the four squares stand in)",
    )
    p.add_argument("--seed", type=int, default=0, help="seed of every random draw")


def register(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    sim = subparsers.add_parser(
        "simulate",
        help="run the paper's experiments in the kinematic simulator against the service",
        description="Drive the e-puck2 through the test cases, stream noisy CSI to the service, "
        "and write a CSV of every frame plus a Markdown report with plots.",
        formatter_class=_HELP,
    )
    _service_arguments(sim)
    _source_arguments(sim)
    sim.add_argument("--cases", nargs="+", choices=CASES, default=list(CASES), help="cases")
    sim.add_argument(
        "--noise", nargs="+", choices=_NOISE, default=list(_NOISE), help="noise levels"
    )
    sim.add_argument(
        "--antennas",
        nargs="+",
        type=int,
        choices=ANTENNA_COUNTS,
        default=list(ANTENNA_COUNTS),
        help="antenna counts (one bundle each on the service)",
    )
    sim.add_argument(
        "--kalman",
        nargs="+",
        choices=_KALMAN,
        default=list(_KALMAN),
        help="Kalman options: off (raw), the paper's filter, our tuned filter",
    )
    sim.add_argument(
        "--odometry",
        nargs="+",
        choices=("on", "off"),
        default=["off"],
        help="run the tuned filter without the robot's wheel odometry (off), with it, posted at "
        "every simulator step (on), or both (on off: adds the 'tuned + odometry' rows)",
    )
    sim.add_argument(
        "--rate",
        type=_rate,
        default="paper",
        help="frames/s: 'paper' (5/4/4/3 for 8/16/32/64 antennas), 'every' step, or a number",
    )
    sim.add_argument(
        "--no-initial-pose",
        action="store_true",
        help="do not give the filters the true start pose (the paper's filter had it)",
    )
    sim.add_argument(
        "--process-noise",
        type=float,
        default=None,
        help="tuned filter's white-noise acceleration variance, (m/s^2)^2 (unset: the service's)",
    )
    sim.add_argument(
        "--gate-chi2",
        type=float,
        default=None,
        help="tuned filter's Mahalanobis gate, chi-square 2 dof (unset: the service's)",
    )
    sim.add_argument(
        "--initial-speed-std",
        type=float,
        default=0.1,
        help="the filters' speed std at the start pose, m/s (the e-puck2 cruises at 0.06 m/s)",
    )
    sim.add_argument(
        "--reinit-after",
        type=int,
        default=None,
        help="tuned filter re-initialises after this many rejections (unset: the service's)",
    )
    sim.add_argument(
        "--pace",
        type=float,
        default=None,
        help="stream each run at this multiple of real time (1: as the robot drove), so that "
        "the live map (/ui) shows the robots moving; unset: as fast as the service answers",
    )
    sim.add_argument("--out", type=Path, default=Path("results"), help="output directory")
    sim.set_defaults(func=simulate_command)

    replay = subparsers.add_parser(
        "replay",
        help="stream the rows of a tidy CSV (A1S1Mod..., PositionX, PositionY) to the service",
        formatter_class=_HELP,
    )
    replay.add_argument("--csv", type=Path, required=True, help="tidy CSV, positions in mm")
    _service_arguments(replay)
    replay.add_argument("--kalman", choices=_KALMAN, default="tuned", help="Kalman option")
    replay.add_argument(
        "--rate",
        type=float,
        default=None,
        help="frames/s for the timestamps (default: the paper's rate for the antenna count)",
    )
    replay.add_argument("--out", type=Path, default=None, help="write every frame to this CSV")
    replay.set_defaults(func=replay_command)

    route = subparsers.add_parser(
        "route",
        help="write a simulated route's frames as a tidy CSV (for hynn replay)",
        formatter_class=_HELP,
    )
    _source_arguments(route)
    route.add_argument("--case", choices=CASES, default="TC1", help="test case")
    route.add_argument("--antennas", type=int, choices=ANTENNA_COUNTS, default=8, help="antennas")
    route.add_argument("--noise", choices=_NOISE, default="none", help="noise level")
    route.add_argument("--rate", type=_rate, default="paper", help="frames/s, as for simulate")
    route.add_argument("--array", default="ULA", choices=("ULA", "URA", "DIS"), help="array")
    route.add_argument("--out", type=Path, required=True, help="CSV file to write")
    route.set_defaults(func=route_command)


def _fail(command: str, message: str, code: int = 2) -> int:
    print(f"hynn {command}: error: {message}", file=sys.stderr)
    return code


def _client(args: argparse.Namespace) -> LocateClient:
    from simulator_client.client import LocateClient

    api_key = args.api_key
    if args.api_key_file is not None:
        try:
            api_key = args.api_key_file.read_text().strip()
        except (OSError, UnicodeDecodeError) as exc:
            raise SystemExit(f"hynn: error: cannot read --api-key-file: {exc}") from None
    return LocateClient(
        args.url,
        api_key=api_key,
        timeout_s=args.timeout,
        encoding=args.encoding,
        protocol=args.transport,
    )


def _write_mcap(
    records: list[RunRecord], path: Path, models: list[dict[str, Any]], array: str
) -> None:
    """The recording; a raw fix without the bundle's own std gets the validation covariance of
    the array's model for its antenna count (the one the sessions were made with)."""
    import numpy as np

    from simulator_client.recording import write_mcap

    fix_cov = {
        int(m["n_antennas"]): np.asarray(m["validation_error_covariance_mm2"]) / 1e6
        for m in models
        if m["array"] == array and m.get("validation_error_covariance_mm2")
    }
    counts = write_mcap(records, path, fix_cov)
    print(f"wrote {path} ({sum(counts.values())} messages on {len(counts)} topics)")


def simulate_command(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from csi.store import StoreError
    from simulator_client.client import KalmanSpec, ServiceError
    from simulator_client.csi_source import open_source
    from simulator_client.experiment import ExperimentConfig, run_experiment, write_frames_csv
    from simulator_client.report import describe_models, machine, write_report

    try:
        setup = open_source(args.csi, args.store, args.array, args.seed)
        tuned = KalmanSpec(
            True,
            "tuned",
            process_noise=args.process_noise,
            gate_chi2=args.gate_chi2,
            reinit_after=args.reinit_after,
            initial_speed_std=args.initial_speed_std,
        )
        overrides = {"tuned": tuned} if tuned != KalmanSpec.named("tuned") else {}
        config = ExperimentConfig(
            cases=args.cases,
            noise_levels=args.noise,
            antennas=args.antennas,
            kalman=args.kalman,
            rate=args.rate,
            seed=args.seed,
            array=args.array,
            initial_pose=not args.no_initial_pose,
            kalman_overrides=overrides,
            odometry=tuple(sorted({choice == "on" for choice in args.odometry})),
            pace=args.pace,
        )
    except (ValueError, OSError, StoreError) as exc:
        return _fail("simulate", str(exc))
    try:
        with _client(args) as client:
            client.wait_ready(timeout_s=args.timeout)
            models = client.models()
            with tqdm(total=config.total_frames(), unit="frame", desc="simulate") as bar:
                records = run_experiment(
                    client,
                    config,
                    setup.source,
                    setup.noise,
                    progress=lambda key, n: bar.update(n),
                )
    except ServiceError as exc:
        return _fail("simulate", str(exc), 1)
    args.out.mkdir(parents=True, exist_ok=True)
    write_frames_csv(records, args.out / "frames.csv")
    if args.mcap is not None:
        _write_mcap(records, args.mcap, models, args.array)
    context: dict[str, Any] = {
        "csi": setup.description,
        "models": describe_models(models, args.antennas, args.array),
        "url": args.url,
        "encoding": args.encoding if args.transport == "http" else "WebSocket /stream, binary",
        "machine": machine(),
        "rate": "the paper's 5/4/4/3 frames/s for 8/16/32/64 antennas"
        if args.rate == "paper"
        else f"{args.rate} frames/s",
        "noise_range": setup.range_description,
        "seed": args.seed,
        "tuned": tuned.to_json(),
    }
    report = write_report(records, args.out, context)
    print(f"wrote {args.out / 'frames.csv'} ({sum(len(r.t_s) for r in records)} frames), {report}")
    return 0


def replay_command(args: argparse.Namespace) -> int:
    import numpy as np

    from csi.features import N_SUBCARRIERS
    from csi.store import StoreError
    from csi.tidy import read_tidy_csv
    from simulator_client.client import KalmanSpec, ServiceError
    from simulator_client.csi_source import RouteFrames, rate_for
    from simulator_client.experiment import RunKey, run_frames, write_frames_csv

    try:
        features, xy_mm = read_tidy_csv(args.csv)
    except StoreError as exc:
        return _fail("replay", str(exc))
    n_antennas = features.shape[1] // (2 * N_SUBCARRIERS)
    try:
        rate = args.rate if args.rate is not None else rate_for(n_antennas, "paper")
    except ValueError as exc:
        return _fail("replay", f"{exc}; pass --rate")
    if rate is None or not rate > 0:
        return _fail("replay", "--rate must be positive")
    frames = RouteFrames(
        steps=np.arange(len(features)),
        t_s=np.arange(len(features)) / rate,
        xy_m=xy_mm / 1000.0,
        features=features,
        n_antennas=n_antennas,
    )
    key = RunKey(args.csv.stem, "recorded", n_antennas, args.kalman)
    try:
        with _client(args) as client:
            models = client.models()
            record = run_frames(
                client, frames, key, KalmanSpec.named(args.kalman), array=args.array
            )
    except ServiceError as exc:
        return _fail("replay", str(exc), 1)
    if args.mcap is not None:
        _write_mcap([record], args.mcap, models, args.array)
    raw = record.errors_mm("raw")
    print(f"{len(frames)} frames of {n_antennas} antennas at {rate:g} frames/s")
    print(f"raw error:      mean {raw.mean():.1f} mm, p90 {np.percentile(raw, 90):.1f} mm")
    if record.filtered:
        est = record.errors_mm()
        print(f"filtered error: mean {est.mean():.1f} mm, p90 {np.percentile(est, 90):.1f} mm")
    lat = record.server_latency_ms
    print(
        f"server latency: p50 {np.percentile(lat, 50):.2f} ms, p99 {np.percentile(lat, 99):.2f} ms"
    )
    if args.out is not None:
        write_frames_csv([record], args.out)
        print(f"wrote {args.out}")
    return 0


def route_command(args: argparse.Namespace) -> int:
    import numpy as np

    from csi.store import StoreError
    from simulator_client.csi_source import open_source, rate_for, route_frames, write_route_csv
    from simulator_client.route import simulate

    try:
        setup = open_source(args.csi, args.store, args.array, args.seed)
        frames = route_frames(
            simulate(args.case),
            setup.source,
            args.antennas,
            setup.noise(args.antennas, args.noise),
            rate_for(args.antennas, args.rate),
            np.random.default_rng(args.seed),
        )
    except (ValueError, OSError, StoreError) as exc:
        return _fail("route", str(exc))
    write_route_csv(args.out, frames)
    print(f"wrote {args.out}: {len(frames)} frames of {args.antennas} antennas ({args.case})")
    return 0
