"""What ``hynn loadtest`` measures: the frames it sends, and every point of one server.

For each antenna count served, a closed-loop run at several concurrencies and an open-loop run
at a fixed arrival rate, with binary (raw float32) and JSON bodies. With transports, each robot
is instead one session (the tuned filter) over HTTP (binary bodies, one frame in flight per
robot: its frames must stay in order) or over a WebSocket (``/stream``, ``depth`` frames in
flight); rounds alternate the transports so that their ratio is measured under the same load on
a shared machine. The server's CPU time is read from /proc when its process id is known.
"""

from __future__ import annotations

import argparse
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from wire import JSON, OCTET

#: Server configurations ``--spawn`` starts: variant and micro-batching.
CONFIGS = ("fp32-batched", "fp32-unbatched", "int8-batched")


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
    return "/locate", JSON, bodies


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


def spawn_args(config: str) -> list[str]:
    variant, batching = config.split("-")
    args = ["--variant", variant, "--log-level", "warning"]
    return [*args, "--no-batching"] if batching == "unbatched" else args


def measure(
    url: str, config: str, args: argparse.Namespace, server_pid: int | None, progress: Any
) -> list[Point]:
    """Every point of one server configuration."""
    from loadtest.http import build_request, run_load
    from loadtest.sockets import Target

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
    from loadtest.http import build_request, run_load
    from loadtest.sockets import Target
    from loadtest.stream import run_ws_load
    from simulator_client.stream import stream_message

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


def legs(args: argparse.Namespace) -> list[tuple[str, int]]:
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
        for robots, round_, (transport, depth), mode in (
            (r, i, leg, m)
            for r in args.robots
            for i in range(args.rounds)
            for leg in legs(args)
            for m in args.session_modes
        ):
            spec = KalmanSpec.named(mode)
            with LocateClient(url) as client:
                sessions = [
                    client.create_session(n, spec, model=model["model_id"]) for _ in range(robots)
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
            label = config if mode == "tuned" else f"{config} {mode}"
            points.append(Point(label, n, transport, summary, share))
            progress.update(1)
    return points
