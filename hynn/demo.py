"""``hynn demo``: the whole system end to end on one machine, with caching.

Each stage is the same ``hynn`` command a user would type, run as a child process, so the demo
is also a worked example of the CLI. Stages whose output already exists (a complete store, a
verified bundle) are skipped; stores and bundles are written atomically by their commands, so an
interrupted run never leaves a cache that looks complete. The service runs only for the stages
that need it and is stopped on every exit path, Ctrl-C included.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from csi.options import add_antennas, add_choices
from wire import bundle_name

STAGES = ("prepare", "evaluate", "simulate", "loadtest", "report")
#: --quick: a smoke run of every stage (a corner of the experiment grid, a short load test).
QUICK_SIMULATE = ("--cases", "TC1", "TC3", "--noise", "none", "high", "--kalman", "off", "tuned")
QUICK_LOADTEST = ("--encodings", "binary", "--concurrency", "1", "8")


def register(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "demo",
        help="run the whole system: data, training, service, experiments, load test, report",
        description="Synthesise the default store and train the default bundles when absent "
        "(both cached), start the service on loopback, run the simulator's experiment grid and "
        "a short load test, stop the service and write REPORT/report.md.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument(
        "--data", type=Path, default=None, help="CSI store, cached (default: data/ula-<grid>mm)"
    )
    add_antennas(p, help="antenna counts (one bundle each)")
    p.add_argument(
        "--quick",
        action="store_true",
        help="smoke run: a corner of the experiment grid and a short load test",
    )
    p.add_argument("--grid-mm", type=float, default=20.0, help="grid pitch of a new store")
    p.add_argument("--models", type=Path, default=Path("models"), help="bundles (cached)")
    p.add_argument(
        "--profile", default=None, help="HyNN profile of new bundles (default: hynn train's)"
    )
    p.add_argument(
        "--epochs", type=int, default=None, help="maximum training epochs (default: hynn train's)"
    )
    p.add_argument("--out", type=Path, default=Path("results"), help="results directory")
    p.add_argument("--port", type=int, default=0, help="service port on 127.0.0.1 (0: any free)")
    p.add_argument(
        "--loadtest-duration",
        type=float,
        # 32 points (4 antenna counts x 2 encodings x 4 loads), each short enough that a cached
        # demo, the odometry runs included, stays within its target (docs/measurements.md, the
        # default bundles' section: the demo's timings)
        default=4.0,
        help="seconds per load-test point",
    )
    add_choices(p, "--stages", STAGES, help="stages to run, in this order")
    p.set_defaults(func=run_demo)


def _hynn(*args: str) -> list[str]:
    return [sys.executable, "-m", "hynn", *args]


def _step(title: str) -> None:
    print(f"\n==> {title}", flush=True)


def _run(command: Sequence[str]) -> None:
    print("$ hynn " + " ".join(command[3:]), flush=True)
    subprocess.run(command, check=True)


def _profile(args: argparse.Namespace) -> list[str]:
    """Training options the user gave; the others are left to `hynn train`'s defaults."""
    given = [("--profile", args.profile), ("--epochs", args.epochs)]
    return [flag for name, value in given if value is not None for flag in (name, str(value))]


def _store_ready(path: Path) -> bool:
    from csi.store import CsiStore, StoreError

    try:
        CsiStore.open(path)
    except StoreError:
        return False
    return True


def _bundle_ready(path: Path) -> bool:
    from csi.bundle import BundleError, BundleManifest

    try:
        BundleManifest.load(path)
    except BundleError:
        return False
    return True


def _prepare(args: argparse.Namespace) -> None:
    _step("1/5 data: the default synthetic store")
    if _store_ready(args.data):
        print(f"cached: {args.data}")
    else:
        _run(_hynn("data", "synth", "--grid-mm", str(args.grid_mm), "--out", str(args.data)))
    _step("2/5 models: one HyNN bundle per antenna count")
    missing = [
        str(a) for a in args.antennas if not _bundle_ready(args.models / bundle_name("ULA", a))
    ]
    if not missing:
        print(f"cached: {args.models}/ula-{{{','.join(map(str, args.antennas))}}}")
    else:
        options = ["--antennas", *missing, *_profile(args)]
        _run(_hynn("train", "--data", str(args.data), *options, "--out", str(args.models)))


def _report(args: argparse.Namespace, seconds: float) -> Path:
    parts = [
        "# HyNN-Locate demo report",
        "",
        "Everything below was measured on this machine on synthetic CSI (the physical channel "
        "model of `csi.channel`), not on the real KU Leuven data; the paper's figures, where "
        "shown, were measured on the real data and are quoted for comparison only.",
        "",
        f"Demo wall time: {seconds / 60:.1f} min.",
    ]
    for title, rel in (
        ("Accuracy of the bundles", "evaluation/evaluation.md"),
        ("The paper's three experiments", "experiments/report.md"),
        ("Load test", "loadtest/loadtest.md"),
    ):
        path = args.out / rel
        if path.is_file():
            body = path.read_text().replace("](", f"]({Path(rel).parent}/")
            body = "\n".join(
                "#" + line if line.startswith("#") else line for line in body.splitlines()
            )
            parts += ["", f"## {title}", "", f"(from [{rel}]({rel}))", "", body]
    report = args.out / "report.md"
    report.write_text("\n".join(parts) + "\n")
    return report


def _evaluate_command(args: argparse.Namespace) -> list[str]:
    # The random split with HyNN and k-NN reuses the bundles; `hynn evaluate` with its defaults
    # adds the spatial split and the single-branch baselines (much longer).
    options = ["--splits", "random", "--methods", "hynn", "knn"]
    where = ["--data", str(args.data), "--models", str(args.models)]
    out = ["--out", str(args.out / "evaluation")]
    return _hynn(
        "evaluate", *where, "--antennas", *map(str, args.antennas), *options, *_profile(args), *out
    )


def _simulate_command(args: argparse.Namespace, url: str) -> list[str]:
    quick = QUICK_SIMULATE if args.quick else ()
    out = ["--out", str(args.out / "experiments")]
    where = ["--url", url, "--store", str(args.data)]
    # every robot has wheel odometry: the tables show the tuned filter with it and without
    odometry = ["--odometry", "on", "off"]
    return _hynn(
        "simulate", *where, "--antennas", *map(str, args.antennas), *quick, *odometry, *out
    )


def _loadtest_command(args: argparse.Namespace, url: str, pid: int) -> list[str]:
    quick = QUICK_LOADTEST if args.quick else ()
    options = [
        "--duration",
        str(args.loadtest_duration),
        "--antennas",
        *map(str, args.antennas),
        "--server-pid",
        str(pid),
    ]
    return _hynn("loadtest", "--url", url, *options, *quick, "--out", str(args.out / "loadtest"))


def run_demo(args: argparse.Namespace) -> int:
    from simulator_client.local_server import ServerError, local_service

    started = time.monotonic()
    os.environ.setdefault("MPLBACKEND", "Agg")
    if args.data is None:
        args.data = Path(f"data/ula-{args.grid_mm:g}mm")
    try:
        if "prepare" in args.stages:
            _prepare(args)
        if "evaluate" in args.stages:
            _step("3/5 evaluation: HyNN against k-NN on held-out positions")
            _run(_evaluate_command(args))
        if {"simulate", "loadtest"} & set(args.stages):
            log = args.out / "service.log"
            print(f"$ hynn serve --models {args.models} --host 127.0.0.1   (log: {log})")
            with local_service(args.models, port=args.port, log=log) as (url, pid):
                print(f"service ready at {url}", flush=True)
                if "simulate" in args.stages:
                    _step("4/5 experiments: TC1-TC3 x noise x antennas x Kalman x odometry")
                    _run(_simulate_command(args, url))
                if "loadtest" in args.stages:
                    _step("5/5 load test: frames/s and latency per antenna count")
                    _run(_loadtest_command(args, url, pid))
    except subprocess.CalledProcessError as exc:
        failed = " ".join(exc.cmd[3:])
        print(f"hynn demo: a stage failed (exit {exc.returncode}): hynn {failed}", file=sys.stderr)
        return 1
    except ServerError as exc:
        print(f"hynn demo: {exc}", file=sys.stderr)
        return 1
    if "report" in args.stages:
        report = _report(args, time.monotonic() - started)
        print(f"\nreport: {report}")
    print(f"demo finished in {(time.monotonic() - started) / 60:.1f} min")
    return 0
