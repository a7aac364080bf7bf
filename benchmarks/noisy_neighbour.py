"""Noisy neighbour: does key B's flood of one channel slow, starve or evict key A?

    .venv/bin/python benchmarks/noisy_neighbour.py --models models/ --duration 8

Its own ``hynn serve`` on 127.0.0.1 with keys ``a`` and ``b``. A sends stateless /locate
frames at a fixed rate on one connection (open loop: latency counts from when a frame was due)
and feeds a few sessions a frame a second, idle and while B floods one channel at a time: its
top frame rate, /live feeds over 2,000 sessions, /stream with the largest and oversized
messages, session creations. B runs in a child process, never in A's interpreter. Loopback
only; every loop is bounded in count and time; the server stops on any exit.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import multiprocessing as mp
import os
import sys
import threading
import time
from collections import Counter
from contextlib import suppress
from functools import partial
from pathlib import Path
from typing import Any

import httpx
import websockets
from websockets.asyncio.client import connect

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from csi.bundle import BundleError, BundleManifest  # noqa: E402
from csi.geometry import N_ANTENNAS, N_SUBCARRIERS  # noqa: E402
from csi.options import add_choices  # noqa: E402
from loadtest.http import build_request, run_load  # noqa: E402
from loadtest.measure import cpu_seconds, frame_bodies  # noqa: E402
from loadtest.provenance import provenance  # noqa: E402
from loadtest.sockets import LoadError, Target  # noqa: E402
from simulator_client.local_server import local_service  # noqa: E402
from simulator_client.stream import stream_message  # noqa: E402
from wire import API_KEY_HEADER, OCTET  # noqa: E402

KEYS = {"a": "noisy-neighbour-key-a", "b": "noisy-neighbour-key-b"}
FLOODS = ("frames", "live", "stream", "sessions")
OVERSIZED = 4 * 1024 * 1024
HEADERS = {who: {API_KEY_HEADER: key} for who, key in KEYS.items()}
Statuses = Counter[str]


def check_models(models: Path) -> None:
    """Exit with a clear message unless ``models`` holds an 8-antenna bundle."""
    dirs = [models] if (models / "manifest.json").is_file() else sorted(models.glob("*/"))
    for d in dirs:
        with suppress(BundleError):
            if BundleManifest.load(d, verify=False).n_antennas == 8:
                return
    raise SystemExit(
        f"noisy_neighbour: no 8-antenna bundle in {models}: run `hynn train --antennas 8` "
        "(it writes models/ula-8) or point --models at a directory that holds one"
    )


def rss_mib(pid: int) -> float:
    lines = Path(f"/proc/{pid}/status").read_text().splitlines()
    return next(int(ln.split()[1]) for ln in lines if ln.startswith("VmRSS:")) / 1024


class Feeder(threading.Thread):
    """A's sessions, each fed one frame a second; counts what the server accepted."""

    def __init__(self, url: str, model: dict[str, Any], body: bytes, n: int = 3) -> None:
        super().__init__(daemon=True)
        self.http = httpx.Client(base_url=url, headers=HEADERS["a"], timeout=10.0)
        self.model, self.body, self.n, self.octet = model, body, n, {"Content-Type": OCTET}
        self.failed, self.lock, self.stopping = 0, threading.Lock(), threading.Event()
        self.renew()

    def renew(self) -> None:
        """Fresh sessions in place of all of them (after a check found losses)."""
        with self.lock:
            self.sent: dict[str, int] = {}
            for _ in range(self.n):
                r = self.http.post("/sessions", json={"model": self.model["model_id"]})
                r.raise_for_status()
                self.sent[r.json()["session_id"]] = 0

    def run(self) -> None:
        layout = self.model["feature_layout"]
        for _ in range(100_000):
            if self.stopping.wait(1.0):
                return
            with self.lock:
                for sid, k in self.sent.items():
                    path = f"/locate?session_id={sid}&timestamp={k + 1}.0&layout={layout}"
                    try:
                        r = self.http.post(path, content=self.body, headers=self.octet)
                        r.raise_for_status()
                        self.sent[sid] = k + 1
                    except httpx.HTTPError:
                        self.failed += 1

    def lost(self) -> int:
        """Sessions gone (not 200) or whose frame count differs from what A had answered."""
        with self.lock:
            answers = [(self.http.get(f"/sessions/{sid}"), k) for sid, k in self.sent.items()]
        return sum(r.status_code != 200 or r.json()["frames"] != k for r, k in answers)


def _b_sessions(
    url: str, model_id: str, n: int, frame: bytes | None, limit_s: float
) -> tuple[list[str], Statuses]:
    """``n`` tries to create a B session (16 at a time, for at most ``limit_s``), each given
    ``frame`` when there is one."""
    made: list[str] = []
    statuses, tries = Statuses(), iter(range(n))

    async def worker(client: httpx.AsyncClient, end: float) -> None:
        for _ in tries:
            if time.monotonic() >= end:
                return
            try:
                r = await client.post("/sessions", json={"model": model_id})
                statuses[f"POST /sessions {r.status_code}"] += 1
                if r.status_code != 201:
                    continue
                made.append(sid := r.json()["session_id"])
                if frame is not None:
                    path = f"/locate?session_id={sid}&timestamp=1.0"
                    f = await client.post(path, content=frame, headers={"Content-Type": OCTET})
                    statuses[f"POST /locate {f.status_code}"] += 1
            except httpx.HTTPError as exc:
                statuses[f"POST /sessions {type(exc).__name__}"] += 1

    async def main() -> None:
        async with httpx.AsyncClient(base_url=url, headers=HEADERS["b"], timeout=10.0) as c:
            end = time.monotonic() + limit_s
            await asyncio.gather(*(worker(c, end) for _ in range(16)))

    asyncio.run(main())
    return made, statuses


def flood_frames(url: str, model: dict[str, Any], bodies: list[bytes], end: float) -> Statuses:
    """8 connections in closed loop: even ones stateless frames, odd ones a session's."""
    target, layout = Target.from_url(url), model["feature_layout"]
    sids, statuses = _b_sessions(url, model["model_id"], 4, None, 10.0)

    def request(i: int, k: int) -> bytes:
        if i % 2 == 0 or not sids:
            path = f"/locate?model={model['model_id']}&layout={layout}"
        else:
            path = f"/locate?session_id={sids[i // 2 % len(sids)]}&timestamp={k + 1}.0"
            path += f"&layout={layout}"
        return build_request(target, "POST", path, bodies[k % len(bodies)], OCTET, HEADERS["b"])

    result = run_load(target, request, duration_s=max(0.1, end - time.monotonic()), concurrency=8)
    return statuses + Counter({f"POST /locate {s}": n for s, n in result.status_counts.items()})


async def _feed(client: httpx.AsyncClient, end: float, statuses: Statuses) -> None:
    """One /live reader: read until ``end``; refused, try again a second later."""
    while (left := end - time.monotonic()) > 0:
        try:
            async with client.stream("GET", "/live?interval=0.05&limit=500", timeout=left) as r:
                statuses[f"GET /live {r.status_code}"] += 1
                if r.status_code == 200:
                    async for _ in r.aiter_bytes():
                        if time.monotonic() >= end:
                            return
                    continue
        except httpx.TimeoutException:
            return
        except httpx.HTTPError as exc:
            statuses[f"GET /live {type(exc).__name__}"] += 1
        await asyncio.sleep(min(1.0, max(0.0, end - time.monotonic())))


async def flood_live(url: str, end: float, feeds: int = 40) -> Statuses:
    statuses, limits = Statuses(), httpx.Limits(max_connections=feeds + 4)
    async with httpx.AsyncClient(base_url=url, headers=HEADERS["b"], limits=limits) as c:
        await asyncio.gather(*(_feed(c, end, statuses) for _ in range(feeds)))
    return statuses


async def _pipeline(ws: Any, message: bytes, end: float, statuses: Statuses) -> None:
    """Send ``message`` as fast as the socket takes it until ``end``; tally the answers."""

    async def read() -> None:
        async for answer in ws:
            at = (text := str(answer)).find('"status":')
            statuses[f"WS /stream answer {text[at + 9 : at + 12] if at >= 0 else 200}"] += 1

    reader = asyncio.create_task(read())
    try:
        while (left := end - time.monotonic()) > 0 and not reader.done():
            await asyncio.wait_for(ws.send(message), left)
            statuses["WS /stream sent"] += 1
    except TimeoutError:
        return
    finally:
        reader.cancel()
    if ws.close_code is not None:
        statuses[f"WS /stream close {ws.close_code}"] += 1


async def _socket(uri: str, message: bytes, end: float, statuses: Statuses) -> None:
    """One /stream socket of ``message``s, opened again whenever the server closes it."""
    for _ in range(1_000):
        if time.monotonic() >= end:
            return
        try:
            async with connect(uri, additional_headers=HEADERS["b"], max_size=None) as ws:
                await _pipeline(ws, message, end, statuses)
        except websockets.InvalidStatus as exc:
            statuses[f"WS /stream handshake {exc.response.status_code}"] += 1
            await asyncio.sleep(0.5)
        except websockets.ConnectionClosed as exc:
            statuses[f"WS /stream close {exc.rcvd.code if exc.rcvd else 'lost'}"] += 1
        except OSError as exc:
            statuses[f"WS /stream {type(exc).__name__}"] += 1
            await asyncio.sleep(0.5)


async def flood_stream(url: str, model: dict[str, Any], end: float) -> Statuses:
    """2 sockets of messages the size of the largest valid frame (every antenna's features:
    too many for this model, so each is answered with an error), 2 of 4 MiB ones."""
    biggest = stream_message(bytes(N_ANTENNAS * N_SUBCARRIERS * 2 * 4), 1.0)
    messages = [biggest, stream_message(bytes(OVERSIZED), 1.0)]
    uri = url.replace("http://", "ws://") + f"/stream?model={model['model_id']}"
    statuses = Statuses()
    await asyncio.gather(*(_socket(uri, messages[i % 2], end, statuses) for i in range(4)))
    return statuses


def flood_sessions(url: str, model_id: str, end: float, n: int = 20_000) -> Statuses:
    target = Target.from_url(url)
    body = json.dumps({"model": model_id}).encode()
    request = build_request(target, "POST", "/sessions", body, "application/json", HEADERS["b"])
    left = max(0.1, end - time.monotonic())
    result = run_load(target, [request], duration_s=left, concurrency=8, max_requests=n)
    return Counter({f"POST /sessions {s}": n for s, n in result.status_counts.items()})


def flood_worker(kind: str, url: str, model: dict[str, Any], duration: float, queue: Any) -> None:
    """The child: set up (live: 2,000 sessions with a frame each), say ready, flood, report."""
    statuses = Statuses()
    _, _, bodies = frame_bodies(model["model_id"], 8, model["feature_layout"], "binary")
    if kind == "live":
        statuses += _b_sessions(url, model["model_id"], 2_000, bodies[0], 60.0)[1]
    queue.put("ready")
    end = time.monotonic() + duration
    try:
        if kind == "frames":
            statuses += flood_frames(url, model, bodies, end)
        elif kind in ("live", "stream"):
            flood = flood_live(url, end) if kind == "live" else flood_stream(url, model, end)
            statuses += asyncio.run(flood)
        else:
            statuses += flood_sessions(url, model["model_id"], end)
    except (LoadError, httpx.HTTPError, OSError) as exc:
        statuses[f"client error {type(exc).__name__}: {exc}"[:120]] += 1
    queue.put(dict(statuses))


def measure(kind: str | None, ctx: dict[str, Any], args: argparse.Namespace) -> dict[str, Any]:
    """One row: A's probe while B floods ``kind`` (None: idle), and the server's costs."""
    pid, feeder = ctx["pid"], ctx["feeder"]
    rss0, failed0 = rss_mib(pid), feeder.failed
    child, statuses, spawn = None, {}, mp.get_context("spawn")
    queue: Any = spawn.Queue()
    try:
        if kind is not None:
            flood = (kind, ctx["url"], ctx["model"], args.duration, queue)
            child = spawn.Process(target=flood_worker, args=flood)
            child.start()
            if queue.get(timeout=120) != "ready":
                raise RuntimeError(f"the {kind} flood did not start")
        cpu_start, started = cpu_seconds(pid), time.monotonic()
        probed = ctx["probe"](duration_s=args.duration)
        cpu_during = (cpu_seconds(pid) - cpu_start) / (time.monotonic() - started)
        a = {**probed.summary(), "statuses": probed.status_counts}
        if child is not None:
            statuses = queue.get(timeout=args.duration + 90)
            child.join(30)
    finally:
        if child is not None and child.is_alive():
            child.terminate()
            child.join(10)
    rss1, cpu0 = rss_mib(pid), cpu_seconds(pid)
    time.sleep(2.0)
    cpu_after = (cpu_seconds(pid) - cpu0) / 2.0
    if lost := feeder.lost():
        feeder.renew()
    # refused: every tally but successes, i.e. 4xx/5xx, closes and client-side errors
    refused = {k: v for k, v in statuses.items() if not k.endswith(("sent", " 200", " 201"))}
    return {
        "flood": kind or "idle",
        "a": a,
        "a_lost_sessions": lost,
        "a_failed_frames": a["errors"] + feeder.failed - failed0,
        "rss_mib_before": round(rss0, 1),
        "rss_mib_after": round(rss1, 1),
        "cpu_share_during": round(cpu_during, 3),
        "cpu_share_2s_after": round(cpu_after, 3),
        "b_statuses": statuses,
        "b_refused": sum(refused.values()),
        "b_refused_by_status": refused,
    }


def table(rows: list[dict[str, Any]]) -> str:
    lines = [
        "flood      A p50 ms x idle  A p99 ms x idle A lost A fail  RSS MiB before>after "
        "CPU during, 2s after  B refused (by status)"
    ]
    for r in rows:
        a = r["a"]
        rss = f"{r['rss_mib_before']:.0f} > {r['rss_mib_after']:.0f}"
        refused = ", ".join(f"{k}: {v}" for k, v in sorted(r["b_refused_by_status"].items()))
        lines.append(
            f"{r['flood']:9s} {a['p50_ms']:9.2f} {r['a_p50_ratio']:6.2f} {a['p99_ms']:9.2f} "
            f"{r['a_p99_ratio']:6.2f} {r['a_lost_sessions']:6d} {r['a_failed_frames']:6d} "
            f"{rss:>21s} {r['cpu_share_during']:6.2f} {r['cpu_share_2s_after']:6.2f}       "
            f"{r['b_refused']} ({refused or '-'})"
        )
    return "\n".join(lines)


def run(args: argparse.Namespace) -> dict[str, Any]:
    os.environ["HYNN_API_KEYS"] = json.dumps([f"{who}:{key}" for who, key in KEYS.items()])
    log = args.out.with_suffix(".log")
    with local_service(args.models, extra_args=["--log-level", "warning"], log=log) as (url, pid):
        models = httpx.get(url + "/models", headers=HEADERS["a"], timeout=10).json()
        model = next(m for m in models if m["n_antennas"] == 8)
        path, _, bodies = frame_bodies(model["model_id"], 8, model["feature_layout"], "binary")
        target = Target.from_url(url)
        requests = [build_request(target, "POST", path, b, OCTET, HEADERS["a"]) for b in bodies]
        run_load(target, requests, duration_s=0.5, concurrency=2)  # warm-up
        feeder = Feeder(url, model, bodies[0])
        feeder.start()
        # A's stateless frames: open loop at --rate on one connection
        probe = partial(run_load, target, requests, concurrency=1, rate=args.rate)
        ctx = {"url": url, "pid": pid, "model": model, "probe": probe, "feeder": feeder}
        rows = []
        try:
            for kind in [None, *args.floods]:
                print(f"measuring {kind or 'idle'} ...", flush=True)
                rows.append(row := measure(kind, ctx, args))
                for q in ("p50", "p99"):
                    row[f"a_{q}_ratio"] = round(row["a"][f"{q}_ms"] / rows[0]["a"][f"{q}_ms"], 2)
        finally:
            feeder.stopping.set()
            feeder.join(5)
    return {"rows": rows, "table": table(rows)}


def main() -> int:
    raw = argparse.RawDescriptionHelpFormatter
    p = argparse.ArgumentParser(description=__doc__, formatter_class=raw)
    p.add_argument("--models", type=Path, default=Path("models"), help="bundles directory")
    p.add_argument("--duration", type=float, default=8.0, help="seconds per flood")
    p.add_argument("--rate", type=float, default=20.0, help="A's stateless frames per second")
    add_choices(p, "--floods", FLOODS, help="floods to run, in this order")
    p.add_argument("--out", type=Path, default=Path("results/noisy_neighbour.json"))
    args = p.parse_args()
    if not 0 < args.duration <= 120 or not 0 < args.rate <= 200:
        p.error("--duration must be in (0, 120] s and --rate in (0, 200] /s")
    check_models(args.models)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    report = {"provenance": provenance(sys.argv), "duration_s": args.duration, "rate": args.rate}
    report.update(run(args))
    print(report["table"])
    args.out.write_text(json.dumps(report, indent=2) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except KeyboardInterrupt:
        sys.exit("noisy_neighbour: interrupted (the server and B's client were stopped)")
