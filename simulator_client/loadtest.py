"""``hynn loadtest``: frames/s and latency of ``/locate`` per antenna count, over loopback HTTP.

For each antenna count served, a closed-loop run at several concurrencies and an open-loop run
at a fixed arrival rate, with binary (raw float32) and JSON bodies, driven by the lean generator
of :mod:`simulator_client.loadgen`. Against ``--url`` it measures the server as it runs; with
``--spawn MODELS`` it starts ``hynn serve`` itself for each server configuration (fp32 or int8,
with or without micro-batching), so that one command fills the whole table, and reads the
server's CPU time from /proc. The paper's 5/4/4/3 predictions/s stand beside every figure.

With ``--transports http ws`` it compares instead how robots' frames travel: each of
``--robots`` connections is one robot's session (the tuned filter), over HTTP (binary bodies,
one frame in flight per robot: its frames must stay in order) or over a WebSocket (``/stream``,
``--depth`` frames in flight per robot; several depths are several WS legs). Rounds alternate
HTTP and WS (``--rounds`` of each), so
that the ratio is measured under the same load on a shared machine.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from csi.paper import ANTENNA_COUNTS
from csi.paper import RATES_HZ as PAPER_RATE

_FMT = argparse.ArgumentDefaultsHelpFormatter
OCTET = "application/octet-stream"
CONFIGS = ("fp32-batched", "fp32-unbatched", "int8-batched")


def register(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "loadtest",
        help="measure frames/s and latency of /locate per antenna count (loopback only)",
        description="Closed-loop runs at several concurrencies and an open-loop run at a fixed "
        "rate, for binary and JSON bodies, per antenna count. Bounded in time and requests; "
        "targets 127.0.0.1 only. Writes loadtest.json, loadtest.md and loadtest.png.",
        formatter_class=_FMT,
    )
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
    p.add_argument(
        "--configs",
        nargs="+",
        choices=CONFIGS,
        default=list(CONFIGS),
        help="server configurations with --spawn",
    )
    p.add_argument(
        "--antennas",
        nargs="+",
        type=int,
        choices=ANTENNA_COUNTS,
        default=list(ANTENNA_COUNTS),
        help="antenna counts (one bundle each)",
    )
    p.add_argument(
        "--encodings",
        nargs="+",
        choices=["binary", "json"],
        default=["binary", "json"],
        help="request bodies",
    )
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
    p.add_argument("--duration", type=float, default=5.0, help="seconds per measurement")
    p.add_argument(
        "--max-requests", type=int, default=100_000, help="most requests per measurement"
    )
    p.add_argument("--out", type=Path, default=Path("results/loadtest"), help="output directory")
    p.set_defaults(func=_command)


@dataclass(frozen=True)
class Point:
    """One measurement: where, what and how it was loaded, and what came back."""

    config: str
    n_antennas: int
    encoding: str
    summary: dict[str, Any]
    server_cpu_share: float | None


def frame_bodies(
    model_id: str, n_antennas: int, layout: str, encoding: str, n: int = 16
) -> tuple[str, str, list[bytes]]:
    """(path, content type, bodies) of ``n`` stateless frames at random positions."""
    import numpy as np
    import orjson

    from csi.channel import ChannelModel
    from csi.features import to_features
    from csi.geometry import antenna_indices, grid_positions_mm

    rng = np.random.default_rng(0)
    grid = grid_positions_mm(50.0)
    positions = grid[rng.choice(len(grid), n, replace=False)] + rng.uniform(-20, 20, (n, 2))
    csi = ChannelModel().csi(positions, rng)[:, list(antenna_indices("ULA", n_antennas))]
    if encoding == "binary":
        feats = to_features(csi, layout)  # type: ignore[arg-type]
        bodies = [f.astype("<f4").tobytes() for f in feats]
        return f"/locate?model={model_id}&layout={layout}", OCTET, bodies
    bodies = [
        orjson.dumps(
            {"model": model_id, "csi": {"modulus": np.abs(h), "argument": np.angle(h)}},
            option=orjson.OPT_SERIALIZE_NUMPY,
        )
        for h in csi
    ]
    return "/locate", "application/json", bodies


def served_models(url: str) -> dict[int, dict[str, Any]]:
    """The service's bundles (``GET /models``) by antenna count."""
    import httpx

    response = httpx.get(url + "/models", timeout=10)
    response.raise_for_status()
    return {int(m["n_antennas"]): m for m in response.json()}


def cpu_seconds(pid: int) -> float:
    """utime + stime of a process and its reaped children, from /proc (Linux)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    ticks = sum(int(x) for x in fields[11:15])
    return ticks / os.sysconf("SC_CLK_TCK")


def _model_for(models: dict[int, dict[str, Any]], n: int) -> dict[str, Any]:
    if n not in models:
        raise SystemExit(
            f"hynn loadtest: the service has no {n}-antenna model (it has {sorted(models)})"
        )
    return models[n]


def _spawn_args(config: str) -> list[str]:
    variant, batching = config.split("-")
    args = ["--variant", variant, "--log-level", "warning"]
    return [*args, "--no-batching"] if batching == "unbatched" else args


def measure(
    url: str, config: str, args: argparse.Namespace, server_pid: int | None, progress: Any
) -> list[Point]:
    """Every point of one server configuration."""
    from simulator_client.loadgen import Target, build_request, run_load

    target = Target.from_url(url)
    models = served_models(url)
    points = []
    for n in args.antennas:
        model = _model_for(models, n)
        for encoding in args.encodings:
            path, ctype, bodies = frame_bodies(
                model["model_id"], n, model["feature_layout"], encoding
            )
            requests = [build_request(target, "POST", path, b, ctype) for b in bodies]
            run_load(target, requests, duration_s=0.5, concurrency=4)  # warm-up
            best = 0.0
            runs: list[tuple[int | None, float | None]] = [(c, None) for c in args.concurrency]
            runs.append((max(args.concurrency), -1.0))  # the open-loop point, rate set below
            for concurrency, rate in runs:
                if rate is not None:
                    rate = args.open_rate or max(1.0, args.open_fraction * best)
                cpu0 = cpu_seconds(server_pid) if server_pid else None
                result = run_load(
                    target,
                    requests,
                    duration_s=args.duration,
                    concurrency=concurrency or 1,
                    rate=rate,
                    max_requests=args.max_requests,
                )
                share = None
                if server_pid and cpu0 is not None:
                    share = (cpu_seconds(server_pid) - cpu0) / result.wall_s
                best = max(best, result.throughput)
                points.append(Point(config, n, encoding, result.summary(), share))
                progress.update(1)
    return points


def _drive_sessions(
    transport: str,
    url: str,
    sessions: list[str],
    bodies: list[bytes],
    layout: str,
    args: argparse.Namespace,
    depth: int,
) -> Any:
    """One closed-loop round: each session's frames (5 frames/s of simulated time) on its own
    connection, over HTTP binary bodies or a WebSocket."""
    from simulator_client.client import stream_message
    from simulator_client.loadgen import Target, build_request, run_load, run_ws_load

    target = Target.from_url(url)
    if transport == "ws":
        return run_ws_load(
            target,
            [f"/stream?session_id={sid}&layout={layout}" for sid in sessions],
            lambda i, k: stream_message(bodies[k % len(bodies)], 0.2 * k),
            duration_s=args.duration,
            depth=depth,
            max_messages=args.max_requests,
        )

    def request(i: int, k: int) -> bytes:
        path = f"/locate?session_id={sessions[i]}&timestamp={0.2 * k!r}&layout={layout}"
        return build_request(target, "POST", path, bodies[k % len(bodies)], OCTET)

    return run_load(
        target,
        request,
        duration_s=args.duration,
        concurrency=len(sessions),
        max_requests=args.max_requests,
    )


def _legs(args: argparse.Namespace) -> list[tuple[str, int]]:
    """What one round measures: HTTP (one frame in flight per robot), WS at each depth."""
    legs = [("http", 1)] if "http" in args.transports else []
    return legs + ([("ws", d) for d in args.depth] if "ws" in args.transports else [])


def measure_transports(
    url: str, config: str, args: argparse.Namespace, server_pid: int | None, progress: Any
) -> list[Point]:
    """Robots' sessions over each transport, rounds alternating, for every antenna count."""
    from simulator_client.client import KalmanSpec, LocateClient

    models = served_models(url)
    points = []
    for n in args.antennas:
        model = _model_for(models, n)
        _, _, bodies = frame_bodies(model["model_id"], n, model["feature_layout"], "binary")
        tuned = KalmanSpec.named("tuned")
        for robots, round_, (transport, depth) in (
            (r, i, leg) for r in args.robots for i in range(args.rounds) for leg in _legs(args)
        ):
            with LocateClient(url) as client:
                sessions = [
                    client.create_session(n, tuned, model=model["model_id"]) for _ in range(robots)
                ]
                cpu0 = cpu_seconds(server_pid) if server_pid else None
                result = _drive_sessions(
                    transport, url, sessions, bodies, model["feature_layout"], args, depth
                )
                share = None
                if server_pid and cpu0 is not None:
                    share = (cpu_seconds(server_pid) - cpu0) / result.wall_s
                for sid in sessions:
                    client.delete_session(sid)
            summary = {**result.summary(), "round": round_}
            points.append(Point(config, n, transport, summary, share))
            progress.update(1)
    return points


def _median(points: list[Point], key: str) -> float:
    import numpy as np

    return float(np.median([p.summary[key] for p in points]))


def _cpu_ms(points: list[Point]) -> str:
    """The server's CPU time per frame answered, median of the rounds (n/a without a pid)."""
    import numpy as np

    ms = [
        1000.0 * p.server_cpu_share / p.summary["frames_per_s"]
        for p in points
        if p.server_cpu_share is not None and p.summary["frames_per_s"]
    ]
    return f"{np.median(ms):.2f}" if len(ms) == len(points) else "n/a"


def transport_table(points: list[Point]) -> str:
    """Median frames/s of the rounds per transport, the WS/HTTP ratio, and the tails."""
    lines = [
        "| antennas | robots | WS depth | HTTP frames/s | WS frames/s | WS / HTTP "
        "| HTTP p99 ms | WS p99 ms | server CPU ms/frame HTTP | WS | rounds | errors |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    ws_keys = {
        (p.n_antennas, p.summary["concurrency"], p.summary["depth"])
        for p in points
        if p.encoding == "ws"
    }
    for n, robots, depth in sorted(ws_keys):
        sel = [p for p in points if (p.n_antennas, p.summary["concurrency"]) == (n, robots)]
        by = {
            "http": [p for p in sel if p.encoding == "http"],
            "ws": [p for p in sel if p.encoding == "ws" and p.summary["depth"] == depth],
        }
        if not by["http"] or not by["ws"]:
            continue
        fps = {t: _median(by[t], "frames_per_s") for t in by}
        p99 = {t: _median(by[t], "p99_ms") for t in by}
        errors = sum(p.summary["errors"] for v in by.values() for p in v)
        lines.append(
            f"| {n} | {robots} | {depth} | {fps['http']:.0f} "
            f"| {fps['ws']:.0f} | {fps['ws'] / fps['http']:.2f} | {p99['http']:.2f} "
            f"| {p99['ws']:.2f} | {_cpu_ms(by['http'])} | {_cpu_ms(by['ws'])} "
            f"| {len(by['ws'])} | {errors} |"
        )
    lines += [
        "",
        "Each robot is one session (the tuned filter): HTTP keeps one frame in flight per robot "
        "(its frames must stay in order), WS keeps 'WS depth' frames in flight on the robot's "
        "/stream. Medians of the rounds, which alternate HTTP and WS; 'server CPU ms/frame': "
        "the server process's CPU time per frame answered (from /proc: what a frame costs, "
        "whatever else shares the machine).",
    ]
    return "\n".join(lines)


def _markdown(points: list[Point], generator: str) -> str:
    lines = [
        "| config | antennas | body | mode | conc. | offered /s | frames/s | p50 ms | p95 ms "
        "| p99 ms | max ms | errors | not sent | client CPU | server CPU | paper /s |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for p in points:
        s = p.summary
        offered = f"{s['offered_rate']:.0f}" if s["offered_rate"] else ""
        server = f"{p.server_cpu_share:.2f}" if p.server_cpu_share is not None else "n/a"
        lines.append(
            f"| {p.config} | {p.n_antennas} | {p.encoding} | {s['mode']} | {s['concurrency']} "
            f"| {offered} | {s['frames_per_s']:.0f} | {s['p50_ms']:.2f} | {s['p95_ms']:.2f} "
            f"| {s['p99_ms']:.2f} | {s['max_ms']:.2f} | {s['errors']} | {s['unsent']} "
            f"| {s['client_cpu_share']:.2f} | {server} | {PAPER_RATE[p.n_antennas]:g} |"
        )
    lines += [
        "",
        f"Generator: {generator}. Client and server share this machine's CPU; 'client CPU' and "
        "'server CPU' are the fraction of one core each used during the measurement. "
        "'not sent': open-loop requests that fell due while every connection waited (the server "
        "fell behind the offered rate). "
        "'paper /s' is the paper's measured prediction rate (Webots + ROS 2, one PNG per frame).",
    ]
    return "\n".join(lines)


def _plot(points: list[Point], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    # bodies (binary, json) or, with --transports, robots' sessions (http, ws)
    encodings = [
        e for e in ("binary", "json", "http", "ws") if any(p.encoding == e for p in points)
    ]
    fig, axes = plt.subplots(
        1, len(encodings), figsize=(5.5 * len(encodings), 4.2), sharey=True, squeeze=False
    )
    for ax, encoding in zip(axes[0], encodings, strict=True):
        for key in sorted({(p.config, p.n_antennas) for p in points if p.encoding == encoding}):
            sel = [
                p
                for p in points
                if (p.config, p.n_antennas) == key
                and p.encoding == encoding
                and p.summary["mode"] == "closed"
            ]
            xs = [p.summary["frames_per_s"] for p in sel]
            ys = [p.summary["p99_ms"] for p in sel]
            ax.plot(xs, ys, marker="o", label=f"{key[1]} ant., {key[0]}")
        what = "bodies" if encoding in ("binary", "json") else "sessions"
        ax.set_title(f"{encoding} {what} (closed loop, concurrency 1..N)")
        ax.set_xlabel("frames/s")
        ax.set_yscale("log")
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7)
    axes[0][0].set_ylabel("p99 latency (ms)")
    fig.suptitle("/locate throughput vs tail latency (paper: 3-5 predictions/s)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _command(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from simulator_client.loadgen import LoadError, Target
    from simulator_client.local_server import ServerError, local_service

    if (args.open_rate is not None and args.open_rate <= 0) or args.open_fraction <= 0:
        print("hynn loadtest: error: --open-rate and --open-fraction must be > 0", file=sys.stderr)
        return 2
    generator = "simulator_client.loadgen (raw keep-alive HTTP/1.1 sockets, one process)"
    per_config = len(args.antennas) * len(args.encodings) * (len(args.concurrency) + 1)
    run = measure
    if args.transports:
        if min(args.depth) < 1 or args.rounds < 1 or min(args.robots) < 1:
            print(
                "hynn loadtest: error: --depth, --rounds and --robots must be >= 1", file=sys.stderr
            )
            return 2
        generator = "simulator_client.loadgen (raw HTTP/1.1 and WebSocket sockets, one process)"
        per_config = len(args.antennas) * len(args.robots) * args.rounds * len(_legs(args))
        run = measure_transports
    configs = args.configs if args.spawn else ["as-running"]
    points: list[Point] = []
    try:
        if not args.spawn:
            Target.from_url(args.url)
        with tqdm(total=per_config * len(configs), unit="run", desc="load test") as bar:
            for config in configs:
                if args.spawn:
                    with local_service(args.spawn, extra_args=_spawn_args(config)) as (url, pid):
                        points += run(url, config, args, pid, bar)
                else:
                    points += run(args.url, config, args, args.server_pid, bar)
    except (LoadError, ServerError) as exc:
        print(f"hynn loadtest: error: {exc}", file=sys.stderr)
        return 2
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "loadtest.json").write_text(
        json.dumps(
            {
                "generator": generator,
                "measured_at": time.strftime("%Y-%m-%d %H:%M:%S"),
                "cpu_count": os.cpu_count(),
                "points": [p.__dict__ for p in points],
                "paper_predictions_per_s": PAPER_RATE,
            },
            indent=2,
        )
        + "\n"
    )
    table = _markdown(points, generator)
    if args.transports:
        table = transport_table(points) + "\n\n" + table
    (args.out / "loadtest.md").write_text(table + "\n\n![throughput vs latency](loadtest.png)\n")
    _plot(points, args.out / "loadtest.png")
    print(table)
    print(f"\nwrote {args.out}/loadtest.json, loadtest.md, loadtest.png")
    return 0
