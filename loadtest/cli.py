"""``hynn loadtest``: frames/s and latency of ``/locate`` per antenna count, over loopback HTTP.

Against ``--url`` it measures the server as it runs; with ``--spawn MODELS`` it starts
``hynn serve`` itself for each server configuration (fp32 or int8, with or without
micro-batching), so that one command fills the whole table. With ``--transports http ws`` it
compares instead how robots' frames travel (:mod:`loadtest.measure`). The paper's 5/4/4/3
predictions/s stand beside every figure.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from csi.options import add_antennas, add_choices
from loadtest.measure import CONFIGS
from wire import FILTER_MODES

_FMT = argparse.ArgumentDefaultsHelpFormatter


def register(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "loadtest",
        help="measure frames/s and latency of /locate per antenna count (loopback only)",
        description="Closed-loop runs at several concurrencies and an open-loop run at a fixed "
        "rate, for binary and JSON bodies, per antenna count. Bounded in time and requests; "
        "targets 127.0.0.1 only. Writes loadtest.json, loadtest.md and loadtest.png.",
        formatter_class=_FMT,
    )
    _target_arguments(p)
    _load_arguments(p)
    _transport_arguments(p)
    p.add_argument("--duration", type=float, default=5.0, help="seconds per measurement")
    p.add_argument(
        "--max-requests", type=int, default=100_000, help="most requests per measurement"
    )
    p.add_argument("--out", type=Path, default=Path("results/loadtest"), help="output directory")
    p.set_defaults(func=_command)


def _target_arguments(p: argparse.ArgumentParser) -> None:
    """Which server: one running, or one spawned per configuration."""
    where = p.add_mutually_exclusive_group()
    where.add_argument(
        "--url",
        default="http://127.0.0.1:8000",
        help="a running service (its configuration as it is)",
    )
    where.add_argument(
        "--spawn",
        type=Path,
        default=None,
        metavar="MODELS",
        help="start `hynn serve --models MODELS` per configuration instead",
    )
    p.add_argument(
        "--server-pid",
        type=int,
        default=None,
        help="with --url: the server's process id, to report its CPU share",
    )
    add_choices(p, "--configs", CONFIGS, help="server configurations with --spawn")


def _load_arguments(p: argparse.ArgumentParser) -> None:
    """What is sent and how hard: antenna counts, bodies, closed- and open-loop load."""
    add_antennas(p, help="antenna counts (one bundle each)")
    add_choices(p, "--encodings", ("binary", "json"), help="request bodies")
    p.add_argument(
        "--concurrency",
        nargs="+",
        type=int,
        default=[1, 8, 32],
        help="closed-loop connection counts",
    )
    p.add_argument(
        "--open-fraction",
        type=float,
        default=0.7,
        help="open-loop rate as a fraction of the best closed-loop throughput",
    )
    p.add_argument(
        "--open-rate",
        type=float,
        default=None,
        help="open-loop rate in frames/s instead (e.g. a target: can the server hold it?)",
    )


def _transport_arguments(p: argparse.ArgumentParser) -> None:
    """Robots' sessions over HTTP and WebSocket ``/stream`` instead of stateless frames."""
    p.add_argument(
        "--transports",
        nargs="+",
        choices=["http", "ws"],
        default=None,
        help="compare robots' sessions over HTTP binary bodies and WebSocket /stream instead",
    )
    p.add_argument(
        "--robots",
        nargs="+",
        type=int,
        default=[8],
        help="with --transports: sessions (one connection each)",
    )
    p.add_argument(
        "--depth",
        nargs="+",
        type=int,
        default=[4],
        help="with --transports: frames in flight per WebSocket (one WS leg per depth)",
    )
    p.add_argument(
        "--rounds", type=int, default=3, help="with --transports: alternating rounds per transport"
    )
    add_choices(
        p,
        "--session-modes",
        FILTER_MODES,
        default=["tuned"],
        help="with --transports: the sessions' filter modes, each measured in every round "
        "(its rows labelled 'CONFIG MODE' beside tuned's)",
    )


def _command(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from loadtest.measure import Point, legs, measure, measure_transports, spawn_args
    from loadtest.report import write_results
    from loadtest.sockets import LoadError, Target
    from simulator_client.local_server import ServerError, local_service

    if (args.open_rate is not None and args.open_rate <= 0) or args.open_fraction <= 0:
        print("hynn loadtest: error: --open-rate and --open-fraction must be > 0", file=sys.stderr)
        return 2
    generator = "loadtest.http (raw keep-alive HTTP/1.1 sockets, one process)"
    per_config = len(args.antennas) * len(args.encodings) * (len(args.concurrency) + 1)
    run = measure
    if args.transports:
        if min(args.depth) < 1 or args.rounds < 1 or min(args.robots) < 1:
            print(
                "hynn loadtest: error: --depth, --rounds and --robots must be >= 1", file=sys.stderr
            )
            return 2
        generator = (
            "loadtest.http and loadtest.stream (raw HTTP/1.1 and WebSocket sockets, one process)"
        )
        per_config = len(args.antennas) * len(args.robots) * args.rounds * len(legs(args))
        per_config *= len(args.session_modes)
        run = measure_transports
    configs = args.configs if args.spawn else ["as-running"]
    points: list[Point] = []
    try:
        if not args.spawn:
            Target.from_url(args.url)
        with tqdm(total=per_config * len(configs), unit="run", desc="load test") as bar:
            for config in configs:
                if args.spawn:
                    with local_service(args.spawn, extra_args=spawn_args(config)) as (url, pid):
                        points += run(url, config, args, pid, bar)
                else:
                    points += run(args.url, config, args, args.server_pid, bar)
    except (LoadError, ServerError) as exc:
        print(f"hynn loadtest: error: {exc}", file=sys.stderr)
        return 2
    table = write_results(points, generator, bool(args.transports), args.out)
    print(table)
    print(f"\nwrote {args.out}/loadtest.json, loadtest.md, loadtest.png")
    return 0
