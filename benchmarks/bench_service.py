"""Throughput and latency of ``POST /locate`` on a live uvicorn (127.0.0.1 only).

    .venv/bin/python benchmarks/bench_service.py                       # untrained paper graphs
    .venv/bin/python benchmarks/bench_service.py --models models/      # bundles of hynn train
    .venv/bin/python benchmarks/bench_service.py --antennas 8 64 --seconds 8 --json out.json

For every antenna count, body format (JSON modulus+argument, raw little-endian float32) and
server mode (micro-batching on, off) it prints requests/s and the client-side p50/p99 latency.
The client is lean on purpose (one async httpx process saturates near 800 req/s): several
processes, each driving keep-alive raw sockets in a closed loop with pre-encoded requests. Every
run is bounded in requests and in seconds. Client and server share this machine's CPU (and other
people's work), so read the ratios; speed does not depend on the weights, so without --models the
graphs are freshly initialised networks of the chosen profile.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import multiprocessing as mp
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import orjson

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from csi.bundle import BundleManifest  # noqa: E402
from csi.geometry import antenna_indices  # noqa: E402

FORMATS = ("json", "binary")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def paper_bundles(antennas: list[int], profile: str, out: Path) -> Path:
    """Untrained graphs (bench_model's) with a manifest, so the service loads them."""
    sys.path.insert(0, str(Path(__file__).parent))
    from bench_model import untrained_graph

    for a in antennas:
        path = untrained_graph(a, profile, out)
        BundleManifest(
            model_id=f"ula-{a}",
            array="ULA",
            antenna_indices=list(antenna_indices("ULA", a)),
            feature_layout="polar",
            validation_error_covariance_mm2=[[1e4, 0.0], [0.0, 1e4]],
            variants={"fp32": "model.onnx", "int8": "model.int8.onnx"},
            training={"kind": f"untrained {profile} graph (benchmark)"},
        ).write(path)
        print(f"built {path}", flush=True)
    return out


def bodies(model_id: str, n_antennas: int) -> dict[str, bytes]:
    """One frame of realistic values as a JSON, a msgpack and a raw float32 body."""
    import msgpack

    rng = np.random.default_rng(0)
    mod = rng.uniform(0.0, 1.0, (n_antennas, 100)).astype(np.float32)
    arg = rng.uniform(-np.pi, np.pi, (n_antennas, 100)).astype(np.float32)
    meta = {"model": model_id, "timestamp": 1.0}
    return {
        "json": orjson.dumps(
            {**meta, "csi": {"modulus": mod, "argument": arg}}, option=orjson.OPT_SERIALIZE_NUMPY
        ),
        "msgpack": msgpack.packb(
            {
                **meta,
                "csi": {
                    "modulus": mod.astype("<f4").tobytes(),
                    "argument": arg.astype("<f4").tobytes(),
                },
            }
        ),  # fmt: skip
        "binary": np.stack([mod, arg], axis=-1).reshape(-1).astype("<f4").tobytes(),
    }


def parse_costs(antennas: list[int]) -> list[dict]:
    """Server-side cost of turning each body format into features (in process, no HTTP)."""
    from service.payloads import JSON, MSGPACK, OCTET, parse_locate

    rows = []
    print("\nparsing one /locate body into features (service.payloads, best of 5 x 50):")
    for a in antennas:
        b = bodies("m", a)
        for fmt, ctype in (("json", JSON), ("msgpack", MSGPACK[0]), ("binary", OCTET)):
            best = np.inf
            for _ in range(5):
                t = time.perf_counter()
                for _ in range(50):
                    parse_locate(b[fmt], ctype, {"model": "m"})
                best = min(best, (time.perf_counter() - t) / 50)
            rows.append({"antennas": a, "body": fmt, "bytes": len(b[fmt]), "parse_ms": best * 1e3})
            print(f"  A={a:2d} {fmt:7s} {len(b[fmt]) / 1e3:6.1f} kB  {best * 1e3:8.3f} ms")
    return rows


def requests_for(model_id: str, n_antennas: int) -> dict[str, bytes]:
    """One pre-encoded HTTP/1.1 request per body format of the load test."""
    b = bodies(model_id, n_antennas)
    body_json, feats = b["json"], b["binary"]
    out = {}
    for fmt, path, ctype, body in (
        ("json", "/locate", "application/json", body_json),
        ("binary", f"/locate?model={model_id}&timestamp=1.0", "application/octet-stream", feats),
    ):
        head = (
            f"POST {path} HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: {ctype}\r\n"
            f"Content-Length: {len(body)}\r\n\r\n"
        ).encode()
        out[fmt] = head + body
    return out


async def _connection(
    port: int, request: bytes, quota: list[int], deadline: float, lat: list[float]
) -> int:
    reader, writer = await asyncio.open_connection("127.0.0.1", port)
    errors = 0
    try:
        while quota[0] > 0 and time.perf_counter() < deadline:
            quota[0] -= 1
            t = time.perf_counter()
            writer.write(request)
            head = await reader.readuntil(b"\r\n\r\n")
            length = 0
            for line in head.split(b"\r\n")[1:]:
                if line[:15].lower() == b"content-length:":
                    length = int(line[15:])
            await reader.readexactly(length)
            lat.append(time.perf_counter() - t)
            if not head.startswith(b"HTTP/1.1 200"):
                errors += 1
    finally:
        writer.close()
    return errors


def _client(
    port: int, request: bytes, n: int, connections: int, seconds: float, queue: mp.Queue
) -> None:
    async def run() -> tuple[list[float], int]:
        lat: list[float] = []
        quota = [n]
        deadline = time.perf_counter() + seconds
        errs = await asyncio.gather(
            *(_connection(port, request, quota, deadline, lat) for _ in range(connections))
        )
        return lat, sum(errs)

    queue.put(asyncio.run(run()))


def load(port: int, request: bytes, n: int, procs: int, conns: int, seconds: float) -> dict:
    """Closed-loop load from ``procs`` processes x ``conns`` connections; bounded by n and s."""
    ctx = mp.get_context("fork")
    queue: mp.Queue = ctx.Queue()
    workers = [
        ctx.Process(target=_client, args=(port, request, n // procs, conns, seconds, queue))
        for _ in range(procs)
    ]
    t = time.perf_counter()
    for w in workers:
        w.start()
    results = [queue.get(timeout=seconds + 60) for _ in workers]
    wall = time.perf_counter() - t
    for w in workers:
        w.join()
    lat = np.concatenate([np.asarray(r[0]) for r in results]) * 1000.0
    return {
        "requests": int(lat.size),
        "errors": int(sum(r[1] for r in results)),
        "requests_per_s": lat.size / wall,
        "p50_ms": float(np.percentile(lat, 50)),
        "p99_ms": float(np.percentile(lat, 99)),
    }


def start_server(models: Path, log: Path, batching: bool, variant: str, threads: int) -> tuple:
    port = free_port()
    cmd = [sys.executable, "-m", "service.cli", "serve", "--models", str(models)]
    cmd += ["--host", "127.0.0.1", "--port", str(port), "--threads", str(threads)]
    cmd += ["--variant", variant, "--log-level", "warning"]
    if not batching:
        cmd.append("--no-batching")
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=log.open("ab"), stderr=subprocess.STDOUT)
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"server exited: {log.read_text()[-2000:]}")
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=1) as s:
                s.sendall(b"GET /readyz HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n")
                if s.recv(64).startswith(b"HTTP/1.1 200"):
                    return proc, port
        except OSError:
            pass
        time.sleep(0.3)
    proc.kill()
    raise RuntimeError("server not ready in 300 s")


def main() -> int:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--models", type=Path, default=None, help="bundles dir (ula-N/ inside)")
    p.add_argument("--profile", default="paper", help="profile of the untrained graphs")
    p.add_argument("--antennas", type=int, nargs="+", default=[8, 16, 32, 64])
    p.add_argument("--requests", type=int, default=3000, help="most requests per run")
    p.add_argument("--seconds", type=float, default=10.0, help="most seconds per run")
    p.add_argument("--procs", type=int, default=2, help="client processes")
    p.add_argument("--connections", type=int, default=8, help="keep-alive sockets per process")
    p.add_argument("--variant", choices=("fp32", "int8"), default="fp32")
    p.add_argument("--threads", type=int, default=2, help="ONNX Runtime intra-op threads")
    p.add_argument("--json", type=Path, default=None, help="also write the results here")
    p.add_argument("--parse-only", action="store_true", help="only the in-process parse costs")
    args = p.parse_args()

    parse_rows = parse_costs(args.antennas)
    if args.parse_only:
        return 0
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        models = args.models or paper_bundles(args.antennas, args.profile, Path(tmp) / "m")
        ids = {BundleManifest.load(d, verify=False).n_antennas: BundleManifest.load(d).model_id
               for d in sorted(models.iterdir()) if (d / "manifest.json").is_file()}  # fmt: skip
        for batching in (True, False):
            proc, port = start_server(
                models, Path(tmp) / "server.log", batching, args.variant, args.threads
            )
            try:
                for a in args.antennas:
                    reqs = requests_for(ids[a], a)
                    for fmt in FORMATS:
                        load(port, reqs[fmt], 50, 1, 2, 5.0)  # warm-up
                        r = load(
                            port, reqs[fmt], args.requests, args.procs, args.connections,
                            args.seconds,
                        )  # fmt: skip
                        r.update(antennas=a, body=fmt, batching=batching, body_bytes=len(reqs[fmt]))
                        rows.append(r)
                        print(
                            f"A={a:2d} {fmt:6s} batching={'on ' if batching else 'off'} "
                            f"body {len(reqs[fmt]) / 1e3:6.1f} kB: {r['requests_per_s']:7.0f} req/s"
                            f"  p50 {r['p50_ms']:6.2f} ms  p99 {r['p99_ms']:7.2f} ms"
                            f"  ({r['requests']} requests, {r['errors']} errors)",
                            flush=True,
                        )
            finally:
                proc.terminate()
                proc.wait(20)
    print(
        f"\nclient: {args.procs} processes x {args.connections} keep-alive connections, "
        f"closed loop; server: 1 uvicorn worker, {args.threads} ORT threads, {args.variant}; "
        f"{os.cpu_count()} CPUs shared by client and server"
    )
    if args.json:
        args.json.write_text(json.dumps({"load": rows, "parse": parse_rows}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
