"""What ``hynn simulate``, ``hynn replay`` and ``hynn route`` (:mod:`simulator_client.cli`) do.

Only the standard library at load time (``hynn --help`` stays instant); each handler imports
the rest of the package when it runs.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from simulator_client.client import LocateClient
    from simulator_client.records import RunRecord


def _fail(command: str, message: str, code: int = 2) -> int:
    print(f"hynn {command}: error: {message}", file=sys.stderr)
    return code


def api_key_of(args: argparse.Namespace) -> str | None:
    """The X-API-Key of ``--api-key`` (or HYNN_API_KEY) or ``--api-key-file``."""
    if args.api_key_file is None:
        return args.api_key
    try:
        return str(args.api_key_file.read_text().strip())
    except (OSError, UnicodeDecodeError) as exc:
        raise SystemExit(f"hynn: error: cannot read --api-key-file: {exc}") from None


def _client(args: argparse.Namespace) -> LocateClient:
    from simulator_client.client import LocateClient

    return LocateClient(
        args.url,
        api_key=api_key_of(args),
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
    from simulator_client.client import KalmanSpec
    from simulator_client.csi_source import open_source
    from simulator_client.experiment import ExperimentConfig, run_experiment
    from simulator_client.messages import ServiceError
    from simulator_client.records import write_frames_csv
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
            blockage=args.blockage,
        )
        if args.csi == "dataset" and set(args.blockage) != {"none"}:
            raise ValueError("--blockage needs --csi channel: measured frames cannot be blocked")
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
    from simulator_client.client import KalmanSpec
    from simulator_client.csi_source import RouteFrames, rate_for
    from simulator_client.experiment import run_frames
    from simulator_client.messages import ServiceError
    from simulator_client.records import RunKey, write_frames_csv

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
    if record.misfit is not None and (told := record.misfit[record.misfit >= 0]).size:
        verdict = "misfit" if told[-1] else "fit"
        print(
            f"fixes' fit:     misfit in {int(told.sum())} of {told.size} answers with a verdict, "
            f"the last: {verdict}"
        )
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
