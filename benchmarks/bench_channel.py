"""Speed of the synthetic channel: positions/s for the 64 x 100 ULA frames, in one process.

    .venv/bin/python benchmarks/bench_channel.py [--positions 10000] [--out FILE.json]

Prints wall and CPU seconds per 10,000 positions (the issue's budget: 20 s on 2 cores) and the
peak memory of one generation chunk, so a regression shows without the CLI or the disk.
"""

from __future__ import annotations

import argparse
import os
import resource
import time
from pathlib import Path

import numpy as np

from csi.channel import ChannelModel
from csi.geometry import grid_positions_mm
from loadtest.provenance import write_result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--positions", type=int, default=10_000, help="positions to generate")
    parser.add_argument("--out", type=Path, help="also write the row, with provenance, as JSON")
    args = parser.parse_args()
    model = ChannelModel()
    t0 = time.perf_counter()
    _ = model.amplitude_scale  # one-off calibration on a 100 mm grid
    calibration = time.perf_counter() - t0
    grid = grid_positions_mm(10.0)
    positions = grid[np.random.default_rng(0).choice(len(grid), args.positions, replace=False)]
    rng = np.random.default_rng(1)
    wall0, cpu0 = time.perf_counter(), time.process_time()
    for start in range(0, len(positions), 1024):
        model.csi(positions[start : start + 1024], rng)
    wall, cpu = time.perf_counter() - wall0, time.process_time() - cpu0
    per10k = 10_000 / args.positions
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"machine: {os.cpu_count()} CPUs; calibration {calibration:.2f} s (once per model)")
    print(f"{args.positions} positions x 64 antennas x 100 subcarriers")
    print(f"wall {wall * per10k:.1f} s per 10k positions ({args.positions / wall:.0f} positions/s)")
    print(f"CPU  {cpu * per10k:.1f} s per 10k positions (all threads)")
    print(f"peak RSS {peak_mb:.0f} MB (bounded by the 1,024-position chunk)")
    row = {
        "positions": args.positions,
        "calibration_s": round(calibration, 3),
        "wall_s_per_10k": round(wall * per10k, 2),
        "positions_per_s": round(args.positions / wall, 1),
        "cpu_s_per_10k": round(cpu * per10k, 2),
        "peak_rss_mb": round(peak_mb, 1),
    }
    write_result(args.out, {"rows": [row]})


if __name__ == "__main__":
    main()
