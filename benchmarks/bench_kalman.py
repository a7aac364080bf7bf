"""Per-frame cost of the tracking filter, as the service pays it.

The service rebuilds the filter from the session's plain state on every frame, so each timed
call is ``TrackFilter(config, R, state).step(...)`` on a state that went through JSON. Cases:
a CSI fix without odometry (the constant-velocity filter), a fix with the frame's
odometry (the unicycle EKF), an odometry-only update, a fix with odometry while the heading
is unknown (the bank of heading hypotheses, after a re-localisation), and the paper's filter.
``--tree`` times another checkout's filter (e.g. main's) on the cases its API has, in the same
run.

    .venv/bin/python benchmarks/bench_kalman.py
    .venv/bin/python benchmarks/bench_kalman.py --tree /work/main   # and main's filter
    .venv/bin/python benchmarks/bench_kalman.py --out FILE.json     # and the table as JSON
"""

from __future__ import annotations

import argparse
import importlib
import json
import subprocess
import sys
import time
from dataclasses import asdict
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np

R = np.diag([0.05, 0.08]) ** 2
VELOCITY = (0.06, -0.03)  # m/s along the timed route
HEADING = float(np.arctan2(VELOCITY[1], VELOCITY[0]))


def _route(n: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(0)
    t = 0.25 * np.arange(n)
    truth = np.stack([-1.3 + VELOCITY[0] * t, 3.9 + VELOCITY[1] * t], axis=1)
    return t, truth + rng.normal(0.0, 0.05, truth.shape)


def _time_frames(kalman: Any, case: str, frames: int, repeats: int) -> float:
    """Best-of-``repeats`` mean microseconds per frame."""
    t, z = _route(frames + 1)
    has_odometry = hasattr(kalman, "Odometry")
    speed = float(np.hypot(*VELOCITY))
    odometry = kalman.Odometry(speed, 0.0, 1e-6, 1e-4) if has_odometry else None
    mode = "paper" if case == "paper" else "tuned"
    config = kalman.KalmanConfig(mode=mode)
    bank = case == BANK
    best = float("inf")
    for _ in range(repeats):
        elapsed, timed, i = 0.0, 0, 0
        while timed < frames:
            # A robot with odometry knows its heading (the unicycle runs), except in the bank's
            # case, whose frames are timed while its heading hypotheses are open, from a fresh
            # start each time they close.
            i = 0 if i + 1 >= len(t) else i
            f = kalman.TrackFilter(config, R)
            if "odometry" in case and not bank:
                f.set_pose([float(z[i, 0]), float(z[i, 1])], heading=HEADING)
            else:
                f.set_pose([float(z[i, 0]), float(z[i, 1])])
            f.step(z[i], float(t[i]))
            stored = json.dumps(asdict(f.state))
            started = False
            for i in range(i + 1, len(t)):  # noqa: B020 (i goes on where the start stopped)
                state = kalman.FilterState(**json.loads(stored))  # what a store hands back
                if bank and started and not state.hypotheses:
                    break
                start = time.thread_time()
                f = kalman.TrackFilter(config, R, state)
                if case in ("odometry + fix", BANK):
                    f.step(z[i], float(t[i]), odometry)
                elif case == "odometry only":
                    f.step(None, float(t[i]), odometry)
                else:
                    f.step(z[i], float(t[i]))
                elapsed += time.thread_time() - start
                timed, started = timed + 1, True
                stored = json.dumps(asdict(f.state))
                if timed == frames:
                    break
        best = min(best, elapsed / frames * 1e6)
    return best


BANK = "odometry + fix, heading unknown"
CASES = ("fix (CSI only)", "odometry + fix", "odometry only", BANK, "paper")


def _filter_api() -> Any:
    """The filter's classes as the checkout under test lays them out: ``service.tracking.filter``
    and the modules beside it, or, in a checkout from before them, ``service.tracking.kalman``."""
    try:
        from service.tracking.config import KalmanConfig
        from service.tracking.filter import TrackFilter
        from service.tracking.state import FilterState, Odometry
    except ImportError:
        return importlib.import_module("service.tracking.kalman")
    return SimpleNamespace(
        TrackFilter=TrackFilter,
        KalmanConfig=KalmanConfig,
        FilterState=FilterState,
        Odometry=Odometry,
    )


def _measure(frames: int, repeats: int) -> dict[str, float]:
    kalman = _filter_api()
    has_odometry = hasattr(kalman, "Odometry")
    has_bank = "hypotheses" in kalman.FilterState.__dataclass_fields__
    return {
        case: _time_frames(kalman, case, frames, repeats)
        for case in CASES
        if (has_odometry or "odometry" not in case) and (case != BANK or has_bank)
    }


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--frames", type=int, default=400, help="frames per timed run")
    p.add_argument("--repeats", type=int, default=5, help="runs; the best one counts")
    p.add_argument("--tree", type=Path, default=None, help="another checkout to time as well")
    p.add_argument("--out", type=Path, help="also write the table, with provenance, as JSON")
    p.add_argument("--json", action="store_true", help=argparse.SUPPRESS)  # child mode
    args = p.parse_args()
    if args.json:
        print(json.dumps(_measure(args.frames, args.repeats)))
        return 0
    # Imported by the parent only (a --tree checkout may lack it), before it measures: the load
    # average at the start.
    from loadtest.provenance import write_result

    trees = {"this tree": Path(__file__).resolve().parents[1]}
    if args.tree is not None:
        trees[str(args.tree)] = args.tree.resolve()
    results = {}
    for name, root in trees.items():
        out = subprocess.run(
            [sys.executable, __file__, "--json", "--frames", str(args.frames)]
            + ["--repeats", str(args.repeats)],
            cwd=root,
            env={"PYTHONPATH": str(root), "PATH": "/usr/bin:/bin"},
            capture_output=True,
            text=True,
            check=True,
        )
        results[name] = json.loads(out.stdout)
    print(
        "TrackFilter(config, R, state).step per frame, CPU us of the thread "
        f"(best of {args.repeats} x {args.frames} frames, state through JSON between frames)"
    )
    print(f"| case | {' | '.join(results)} |")
    print("|---|" + "---|" * len(results))
    for case in CASES:
        cells = [f"{r[case]:.1f}" if case in r else "—" for r in results.values()]
        print(f"| {case} | {' | '.join(cells)} |")
    body = {"frames": args.frames, "repeats": args.repeats, "cases": list(CASES), "trees": results}
    write_result(args.out, body)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
