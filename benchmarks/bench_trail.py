"""What the live map's trail costs per frame: before/after in one run.

    .venv/bin/python benchmarks/bench_trail.py                    # an untrained 8-antenna graph
    .venv/bin/python benchmarks/bench_trail.py --models models/   # bundles of hynn train
    .venv/bin/python benchmarks/bench_trail.py --out FILE.json    # and the figures as JSON

Every session record keeps its last ``TRAIL_LENGTH`` results (``service.store.records``), so each
frame pays for building its row and for carrying the longer record through the store. Measured
here: (1) whole /locate calls of one session into the ASGI app in process (memory store), with
the trail and with it switched off, alternating in rounds; (2) the store's own per-frame work on
a record with an empty and a full trail: the memory store's deep copy, the Redis store's JSON
round trip, and the record's size in Redis.
"""

from __future__ import annotations

import argparse
import asyncio
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).parent))

from bench_service import _asgi_call, bodies, paper_bundles  # noqa: E402

import service.locating as locating  # noqa: E402
from loadtest.provenance import write_result  # noqa: E402
from service.store.records import TRAIL_LENGTH, SessionRecord  # noqa: E402
from service.tracking.session import apply_frames, new_session  # noqa: E402


def _without_trail(record: SessionRecord, r_m2: np.ndarray, times: Any, raw_m: Any,
                   odometry: Any, fix_r: Any, stds: Any, inference_ms: float,
                   digests: Any) -> Any:  # fmt: skip
    """The filter step without the trail's row (and the record without a trail)."""
    record.trail.clear()
    return apply_frames(record, r_m2, times, raw_m, odometry, fix_r, digests)


def locate_costs(
    models: Path, model_id: str, n_antennas: int, rounds: int, n: int
) -> dict[str, list[float]]:
    """Microseconds per /locate frame of each round, with the trail and without."""
    from service.app import create_app
    from service.settings import Settings

    async def run() -> dict[str, list[float]]:
        app = create_app(Settings(models=models, log_level="warning", batching=False))
        async with app.router.lifespan_context(app):
            state = app.state.hynn
            while not state.ready:
                if state.load_error:
                    raise SystemExit(state.load_error)
                await asyncio.sleep(0.1)
            model = state.models.find(model_id).model
            record = new_session(model_id, model.r_m2)
            await state.store.create(record)
            body = bodies(model_id, n_antennas)["binary"]
            t = 0.0
            with_trail = locating._filter_and_remember
            times: dict[str, list[float]] = {"with the trail": [], "without": []}
            for r in range(2 * rounds + 2):
                name = "with the trail" if r % 2 else "without"
                locating._filter_and_remember = with_trail if r % 2 else _without_trail  # type: ignore[assignment]
                start = time.perf_counter()
                for _ in range(n):
                    t += 0.2
                    q = f"session_id={record.session_id}&timestamp={t!r}&layout=polar"
                    assert await _asgi_call(app, "POST", "/locate", q.encode(), body) == 200
                if r >= 2:  # the first two rounds warm up
                    times[name].append((time.perf_counter() - start) / n * 1e6)
            locating._filter_and_remember = with_trail  # type: ignore[assignment]
            stored = await state.store.get(record.session_id)
            print(f"\n/locate of one session in process, {model_id}, memory store, no batching")
            print(f"({rounds} alternating rounds of {n} frames; us per frame):")
            for name, values in times.items():
                v = np.asarray(values)
                print(f"  {name:15s} median {np.median(v):7.1f}   best {v.min():7.1f}")
            extra = np.median(times["with the trail"]) - np.median(times["without"])
            print(f"  the trail adds {extra:+.1f} us per frame (median of rounds)")
            print(f"  (the session's trail now holds {len(stored.trail)} rows)")
            return times

    return asyncio.run(run())


def store_costs(model_id: str) -> list[dict[str, Any]]:
    """The record a store writes on every frame, with an empty and with a full trail."""
    record = SessionRecord(model_id=model_id)
    record.filter.x, record.filter.P = [0.1, 2.0, 0.0, 0.0], np.eye(4).tolist()
    row: list[float | None] = [1, 1.8e9, 12.3, -0.8123, 3.2011, 0.03, 0.07]
    row += [-0.8001, 3.1999, 0.0012345, -0.0001234, 0.0034567, 1, 0.412]
    full = record.model_copy(deep=True)
    full.remember([list(row) for _ in range(TRAIL_LENGTH)])
    print(f"\nthe session record per frame ({TRAIL_LENGTH}-row trail), best of 5 x 2000:")
    rows = []
    for name, rec in (("empty trail", record), ("full trail", full)):
        raw = rec.model_dump_json()
        copy = _best(lambda r=rec: r.model_copy(deep=True))
        redis = _best(lambda r=rec: SessionRecord.model_validate_json(r.model_dump_json()))
        print(
            f"  {name:12s} {len(raw):6d} bytes in Redis   memory store copy {copy:6.1f} us   "
            f"Redis JSON round trip {redis:6.1f} us"
        )
        rows.append({"record": name, "bytes": len(raw), "copy_us": copy, "redis_rt_us": redis})
    return rows


def step_costs() -> dict[str, float]:
    """One frame's filter step on a session record, with its trail row and without."""
    r_m2 = np.diag([0.01, 0.04])
    raw = np.array([[0.5, 3.0]])
    stds: list[Any] = [np.array([0.05, 0.1])]
    cov: list[Any] = [np.diag([0.0025, 0.01])]
    print("\none frame's filter step on a record (best of 5 x 2000):")
    costs = {}
    for name, step in (
        ("without", _without_trail),
        ("with the row", locating._filter_and_remember),
    ):
        record = new_session("m", r_m2, pose=[0.5, 3.0])
        clock = iter(range(1, 10**9))

        def one(record: SessionRecord = record, step: Any = step, clock: Any = clock) -> None:
            t = next(clock)
            step(record, r_m2, [t * 0.2], raw, [None], cov, stds, 0.5, [f"frame-{t}"])

        costs[name] = _best(one)
        print(f"  {name:13s} {costs[name]:6.1f} us")
    return costs


def _best(fn: Any, n: int = 2000) -> float:
    best = np.inf
    for _ in range(5):
        start = time.perf_counter()
        for _ in range(n):
            fn()
        best = min(best, (time.perf_counter() - start) / n)
    return float(best * 1e6)


def main() -> int:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--models", type=Path, default=None, help="bundles dir (ula-N/ inside)")
    p.add_argument("--antennas", type=int, default=8, help="the bundle ula-N to call")
    p.add_argument("--rounds", type=int, default=10, help="rounds per variant")
    p.add_argument("--frames", type=int, default=300, help="frames per round")
    p.add_argument("--out", type=Path, help="also write the figures, with provenance, as JSON")
    args = p.parse_args()
    model_id = f"ula-{args.antennas}"
    store = store_costs(model_id)
    step = step_costs()
    with tempfile.TemporaryDirectory() as tmp:
        models = args.models or paper_bundles([args.antennas], "paper", Path(tmp) / "m")
        locate = locate_costs(models, model_id, args.antennas, args.rounds, args.frames)
    settings = {"model": model_id, "trained": args.models is not None, "rounds": args.rounds}
    settings["frames"] = args.frames
    body = {"trail_length": TRAIL_LENGTH, "settings": settings, "store": store, "step_us": step}
    write_result(args.out, {**body, "locate_us": locate})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
