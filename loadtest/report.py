"""The load test's results: ``loadtest.json``, the Markdown tables, and the latency plot."""

from __future__ import annotations

import json
import sys
from pathlib import Path

from csi.paper import RATES_HZ as PAPER_RATE
from loadtest.measure import Point
from loadtest.provenance import provenance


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


def points_table(points: list[Point], generator: str) -> str:
    """Every measurement, a row each, the paper's prediction rate beside it."""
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


def plot(points: list[Point], path: Path) -> None:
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


def write_results(points: list[Point], generator: str, transports: bool, out: Path) -> str:
    """``loadtest.json``, ``loadtest.md`` and ``loadtest.png`` into ``out``; returns the tables."""
    out.mkdir(parents=True, exist_ok=True)
    (out / "loadtest.json").write_text(
        json.dumps(
            {
                "generator": generator,
                "provenance": provenance(sys.argv),
                "points": [p.__dict__ for p in points],
                "paper_predictions_per_s": PAPER_RATE,
            },
            indent=2,
        )
        + "\n"
    )
    table = points_table(points, generator)
    if transports:
        table = transport_table(points) + "\n\n" + table
    (out / "loadtest.md").write_text(table + "\n\n![throughput vs latency](loadtest.png)\n")
    plot(points, out / "loadtest.png")
    return table
