"""Per-frame cost of the ``mcl`` mode (the particle filter) on one core, as the service pays it.

The service rebuilds the filter from the session's stored state on every frame, so each timed
call is ``TrackFilter(config, R, state).step(...)``: the cloud decoded from its stored form,
moved, weighed, resampled when due and encoded again. Cases: a CSI fix without odometry, a fix
with the frame's odometry, and an odometry-only update, at several particle counts; and the
size of a session record's JSON and the cost of its round trip (what a store adds per frame).
The threads of numpy's BLAS are pinned to one before numpy loads.

    .venv/bin/python benchmarks/bench_mcl.py [--counts 250 500 1000 2000] [--frames 400] \
        [--out FILE.json]
"""

from __future__ import annotations

import argparse
import os

for _name in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
    os.environ[_name] = "1"

import platform  # noqa: E402
import time  # noqa: E402
from datetime import UTC, datetime  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from loadtest.provenance import write_result  # noqa: E402
from service.store.records import SessionRecord  # noqa: E402
from service.tracking.config import KalmanConfig, ParticleTuning  # noqa: E402
from service.tracking.filter import TrackFilter  # noqa: E402
from service.tracking.state import FilterState, Odometry  # noqa: E402

R = np.diag([0.05, 0.08]) ** 2
CONFIG = KalmanConfig(mode="mcl")
VELOCITY = (0.06, -0.03)  # m/s
CASES = ("fix", "fix + odometry", "odometry only")


def _time(case: str, count: int, frames: int, repeats: int) -> float:
    """Best-of-``repeats`` mean microseconds per frame."""
    tuning = ParticleTuning(particles=count)
    rng = np.random.default_rng(0)
    odometry = Odometry(float(np.hypot(*VELOCITY)), 0.05, 1e-4, 1e-3)
    best = float("inf")
    for _ in range(repeats):
        f = TrackFilter(CONFIG, R, particle=tuning)
        f.set_pose([0.0, 0.0], t=0.0, heading=float(np.arctan2(VELOCITY[1], VELOCITY[0])))
        state: FilterState = f.state
        elapsed = 0.0
        for i in range(1, frames + 1):
            t = 0.1 * i
            z = np.array(VELOCITY) * t + rng.normal(0.0, 0.05, 2)
            fix = None if case == "odometry only" else z
            odo = None if case == "fix" else odometry
            start = time.perf_counter()
            step_filter = TrackFilter(CONFIG, R, state, particle=tuning)
            step_filter.step(fix, t, odo)
            elapsed += time.perf_counter() - start
            state = step_filter.state
        best = min(best, elapsed / frames * 1e6)
    return best


def _record_cost(count: int, repeats: int = 200) -> tuple[int, float]:
    """A session record's JSON size (bytes) and its dump + validate round trip (us)."""
    f = TrackFilter(CONFIG, R, particle=ParticleTuning(particles=count))
    f.step(np.zeros(2), 0.0)
    f.step(np.array([0.01, 0.0]), 0.1)
    record = SessionRecord(model_id="m", kalman=CONFIG, filter=f.state)
    text = record.model_dump_json()
    start = time.perf_counter()
    for _ in range(repeats):
        SessionRecord.model_validate_json(record.model_dump_json())
    return len(text), (time.perf_counter() - start) / repeats * 1e6


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--counts", type=int, nargs="+", default=[250, 500, 1000, 2000])
    p.add_argument("--frames", type=int, default=400)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--out", type=Path, help="also write the rows, with provenance, as JSON")
    args = p.parse_args()
    default = ParticleTuning().particles
    print(
        f"# bench_mcl {datetime.now(UTC):%Y-%m-%d %H:%M} UTC, {platform.node()}, "
        f"{os.cpu_count()} cpus, numpy {np.__version__}, one thread; default count {default}"
    )
    print(
        "| particles | " + " | ".join(f"{c} us" for c in CASES) + " | record JSON B | JSON rt us |"
    )
    print("|---" * (len(CASES) + 3) + "|")
    rows = []
    for count in args.counts:
        cost = [_time(case, count, args.frames, args.repeats) for case in CASES]
        size, rt = _record_cost(count)
        print(f"| {count} | " + " | ".join(f"{c:.0f}" for c in cost) + f" | {size} | {rt:.0f} |")
        us = {case: round(c, 1) for case, c in zip(CASES, cost, strict=True)}
        rows.append({"particles": count, "us": us, "record_bytes": size, "rt_us": round(rt, 1)})
    settings = {"frames": args.frames, "repeats": args.repeats, "numpy": np.__version__}
    write_result(args.out, {"default_particles": default, "settings": settings, "rows": rows})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
