"""The service's costs: body parsing in process, then /locate over loopback HTTP.

    .venv/bin/python benchmarks/bench_service.py                       # untrained paper graphs
    .venv/bin/python benchmarks/bench_service.py --models models/      # bundles of hynn train
    .venv/bin/python benchmarks/bench_service.py --parse-only
    .venv/bin/python benchmarks/bench_service.py --models models/ --in-process
    .venv/bin/python benchmarks/bench_service.py --in-process --out FILE.json   # and as JSON

First the server-side cost of turning one JSON, msgpack or raw float32 body into features
(``service.api.payloads``, no HTTP), and the cost of whole calls into the ASGI app in process (the
framework's share, without sockets). Then the HTTP measurements of ``hynn loadtest --spawn``: for
every antenna count, body and server configuration (fp32/int8, micro-batching on/off),
closed-loop and open-loop frames/s with p50/p99 latency and the client's and server's CPU share.
Speed does not depend on the weights, so without --models the graphs are freshly initialised
networks of the chosen profile (the paper's widths by default). Client and server share this
machine's CPU: read the ratios. ``--out`` writes the in-process figures with their provenance;
the HTTP part writes its own result files (``hynn loadtest --out``, here ``--loadtest-out``).
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from collections.abc import Awaitable, Callable
from pathlib import Path
from typing import Any

import numpy as np
import orjson

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from csi.bundle import BundleManifest  # noqa: E402
from csi.geometry import antenna_indices  # noqa: E402
from csi.paper import ANTENNA_COUNTS  # noqa: E402
from loadtest.provenance import write_result  # noqa: E402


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


def parse_costs(antennas: list[int]) -> list[dict[str, Any]]:
    """Server-side cost of turning each body format into features (in process, no HTTP)."""
    from service.api.payloads import parse_locate
    from wire import JSON, MSGPACK, OCTET

    rows = []
    print("\nparsing one /locate body into features (service.api.payloads, best of 5 x 50):")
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


async def _asgi_call(app: object, method: str, path: str, query: bytes, body: bytes) -> int:
    """One request straight into the ASGI app: no socket, no HTTP parsing."""
    headers = [(b"content-type", b"application/octet-stream")]
    headers.append((b"content-length", str(len(body)).encode()))
    scope = {
        "type": "http",
        "asgi": {"version": "3.0"},
        "http_version": "1.1",
        "method": method,
        "scheme": "http",
        "path": path,
        "raw_path": path.encode(),
        "root_path": "",
        "query_string": query,
        "headers": headers,
        "client": ("127.0.0.1", 1),
        "server": ("127.0.0.1", 8000),
        "state": {},
    }
    messages = [{"type": "http.request", "body": body, "more_body": False}]
    status = []

    async def receive() -> dict:
        return messages.pop() if messages else {"type": "http.disconnect"}

    async def send(message: dict) -> None:
        if message["type"] == "http.response.start":
            status.append(message["status"])

    await app(scope, receive, send)  # type: ignore[operator]
    return status[0]


async def _best_call_s(
    app: object, calls: list[tuple[str, str, str, bytes, bytes]], name: str, rounds: int, n: int
) -> float:
    """Seconds per call of ``name``, the best of ``rounds`` runs of ``n`` calls."""
    _, method, path, query, body = next(c for c in calls if c[0] == name)
    assert await _asgi_call(app, method, path, query, body) == 200, name
    best = np.inf
    for _ in range(rounds):
        t = time.perf_counter()
        for _ in range(n):
            await _asgi_call(app, method, path, query, body)
        best = min(best, (time.perf_counter() - t) / n)
    return float(best)


def _first_answer_again(predict: Callable[[np.ndarray], Awaitable[np.ndarray]]) -> Callable:
    answers: list[np.ndarray] = []

    async def cached(features: np.ndarray) -> np.ndarray:
        if not answers:
            answers.append(await predict(features))
        return answers[0]

    return cached


def asgi_costs(models: Path, antennas: list[int]) -> list[dict[str, Any]]:
    """Framework cost per call, in process and one at a time: routes without a model, and
    /locate (including one batch-1 ONNX Runtime run in its thread)."""
    import asyncio

    from service.app import create_app
    from service.settings import Settings

    async def run() -> list[dict[str, Any]]:
        app = create_app(Settings(models=models, log_level="warning"))
        async with app.router.lifespan_context(app):
            while not app.state.hynn.ready:
                if app.state.hynn.load_error:
                    raise SystemExit(app.state.hynn.load_error)
                await asyncio.sleep(0.1)
            calls = [
                ("GET /healthz", "GET", "/healthz", b"", b""),
                ("GET /models", "GET", "/models", b"", b""),
            ]
            for a in antennas:
                body = bodies(f"ula-{a}", a)["binary"]
                calls.append(
                    (
                        f"POST /locate, {a} antennas",
                        "POST",
                        "/locate",
                        f"model=ula-{a}".encode(),
                        body,
                    )
                )
            print("\nin-process ASGI calls, one at a time (best of 5 x 300):")
            rows: list[dict[str, Any]] = []
            for name, *_ in calls:
                us = await _best_call_s(app, calls, name, 5, 300) * 1e6
                rows.append({"call": name, "model": "run", "us": us})
                print(f"  {name:28s} {us:8.1f} us")
            # The Python of a /locate alone: each model answers with its first answer again.
            for batcher in (s.batcher for s in app.state.hynn.models.loaded()):
                batcher.predict = _first_answer_again(batcher.predict)  # type: ignore[method-assign]
            print("in-process /locate, the model's answer cached (best of 7 x 1000):")
            for name, *_ in calls[2:]:
                us = await _best_call_s(app, calls, name, 7, 1000) * 1e6
                rows.append({"call": name, "model": "answer cached", "us": us})
                print(f"  {name:28s} {us:8.1f} us")
            return rows

    return asyncio.run(run())


def main() -> int:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--models", type=Path, default=None, help="bundles dir (ula-N/ inside)")
    p.add_argument("--profile", default="paper", help="profile of the untrained graphs")
    p.add_argument("--antennas", type=int, nargs="+", default=list(ANTENNA_COUNTS))
    p.add_argument("--duration", type=float, default=5.0, help="seconds per load-test point")
    p.add_argument(
        "--loadtest-out", type=Path, default=Path("results/bench_service"), help="hynn loadtest's"
    )
    p.add_argument("--out", type=Path, help="also write the in-process figures as JSON")
    p.add_argument("--parse-only", action="store_true", help="only the in-process parse costs")
    p.add_argument("--in-process", action="store_true", help="parse and ASGI costs, no HTTP")
    args = p.parse_args()

    parse = parse_costs(args.antennas)
    graphs = str(args.models) if args.models else f"untrained {args.profile}"
    if args.parse_only:
        write_result(args.out, {"graphs": graphs, "parse": parse})
        return 0
    with tempfile.TemporaryDirectory() as tmp:
        models = args.models or paper_bundles(args.antennas, args.profile, Path(tmp) / "m")
        write_result(
            args.out, {"graphs": graphs, "parse": parse, "asgi": asgi_costs(models, args.antennas)}
        )
        if args.in_process:
            return 0
        antennas = [str(a) for a in args.antennas]
        command = [
            sys.executable,
            "-m",
            "hynn",
            "loadtest",
            "--spawn",
            str(models),
            "--antennas",
            *antennas,
            "--duration",
            str(args.duration),
            "--out",
            str(args.loadtest_out),
        ]
        return subprocess.run(command).returncode


if __name__ == "__main__":
    sys.exit(main())
