"""The paper's recorded TC1 results replayed through our filters: one row per recording.

Each recording (``../shared/data/paper-routes/TC1``) holds the paper's HyNN predictions along
the 24 s straight route with the truth and the paper's own filter output. Frames are
timestamped evenly over the route (frame i at (i + 1) * 24 s / N, the start pose at 0 s). The
fix covariance stands in for a bundle's validation covariance: the paper's Table 2 error of the
antenna count as a circular Gaussian (a per-axis sigma has a mean Euclidean error of
sigma * sqrt(pi / 2)). ``--modes`` adds the other filters' columns (each as a new session
gets it, the robot starting at rest), reported only: these recordings are a test set, never a
tuning one. ``tests/service/test_filter_paper.py`` runs this script and checks the rows of its
``--out`` file.

    .venv/bin/python benchmarks/paper_tc1.py [--recordings ../shared/data/paper-routes/TC1]
        [--modes mcl adaptive] [--out results/paper_tc1.json]
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from csi import paper
from loadtest.provenance import provenance
from service.tracking.area import Area
from service.tracking.config import KalmanConfig
from service.tracking.filter import TrackFilter
from simulator_client.world import load_arena, load_case

RECORDINGS = Path(__file__).resolve().parents[1].parent / "shared/data/paper-routes/TC1"
ROUTE_S = 24.0
#: The tuned filter as the experiment runs it: a robot that starts at rest.
TUNED = KalmanConfig(initial_speed_std=0.1)
#: The modes ``--modes`` may add beside ``tuned`` (``paper`` is the recorded filter's column).
MODES = ("mcl", "adaptive")


@dataclass(frozen=True)
class Recording:
    name: str
    noise: str  # the paper's level: none, low, medium, high
    n_antennas: int
    real: np.ndarray  # [N, 2] m
    predicted: np.ndarray
    kalman: np.ndarray  # the paper's filter output


def recordings(folder: Path = RECORDINGS) -> list[Recording]:
    """The 16 prediction files, or none when the folder is absent."""
    out = []
    for path in sorted(folder.glob("TC1__*_predictions_ULA*.csv")) if folder.is_dir() else []:
        with open(path, newline="") as f:
            rows = list(csv.DictReader(f))

        def xy(name: str, rows: list[dict[str, str]] = rows) -> np.ndarray:
            return np.array([[float(r[name + "X"]), float(r[name + "Y"])] for r in rows]) / 1e3

        level = path.name.split("__")[1].split("_")[0].lower()
        out.append(
            Recording(
                name=path.stem,
                noise={"no": "none"}.get(level, level),
                n_antennas=int(path.stem.rsplit("ULA", 1)[1]),
                real=xy("Real"),
                predicted=xy("Predicted"),
                kalman=xy("Kalman"),
            )
        )
    return out


def arena_area() -> Area:
    arena = load_arena()
    return Area.box(arena.free_x[0], arena.free_y[0], arena.free_x[1], arena.free_y[1])


def replay(rec: Recording, config: KalmanConfig, area: Area | None = None) -> np.ndarray:
    """Our filter's positions [N, 2] (m) on a recording's predictions."""
    sigma_m = paper.TEST_MEAN_ERROR_MM[rec.n_antennas] / 1000.0 / math.sqrt(math.pi / 2)
    f = TrackFilter(config, sigma_m**2 * np.eye(2), area=area)
    start = load_case("TC1").start
    f.set_pose([start.x, start.y], t=0.0)
    n = len(rec.predicted)
    return np.array([f.step(z, (i + 1) * ROUTE_S / n).x[:2] for i, z in enumerate(rec.predicted)])


def mean_error_mm(estimate: np.ndarray, real: np.ndarray) -> float:
    return float(1000.0 * np.linalg.norm(estimate - real, axis=1).mean())


def row(rec: Recording, area: Area, modes: tuple[str, ...] = ()) -> dict[str, Any]:
    """One recording's figures: the raw predictions' and the paper's filter's mean errors, how
    far our ``paper`` mode lies from the paper's filter, the tuned filter's mean error, and
    each of ``modes``' (``MODE_mm``, ``MODE_wins``)."""
    raw = mean_error_mm(rec.predicted, rec.real)
    recorded = mean_error_mm(rec.kalman, rec.real)
    mad = 1000.0 * float(np.abs(replay(rec, KalmanConfig(mode="paper")) - rec.kalman).mean())
    tuned = mean_error_mm(replay(rec, TUNED, area), rec.real)
    others: dict[str, Any] = {}
    for mode in modes:
        mm = mean_error_mm(replay(rec, replace(TUNED, mode=mode), area), rec.real)  # type: ignore[arg-type]
        others[f"{mode}_mm"], others[f"{mode}_wins"] = mm, mm <= min(raw, recorded)
    return {
        "recording": rec.name,
        "noise": rec.noise,
        "n_antennas": rec.n_antennas,
        "raw_mm": raw,
        "paper_filter_mm": recorded,
        "paper_mode_mean_abs_diff_mm": mad,
        "tuned_mm": tuned,
        "tuned_wins": tuned <= min(raw, recorded),
        **others,
    }


def table(rows: list[dict[str, Any]], modes: tuple[str, ...] = ()) -> str:
    extra = "".join(f" {m} mm | {m} <= min |" for m in modes)
    lines = [
        "| recording | raw mm | paper's filter mm | our paper mode: mean abs. diff. mm "
        "| tuned mm | tuned <= min(raw, paper) |" + extra,
        "|---|---|---|---|---|---|" + "---|---|" * len(modes),
    ]
    for r in rows:
        cells = "".join(
            f" {r[f'{m}_mm']:.1f} | {'yes' if r[f'{m}_wins'] else 'no'} |" for m in modes
        )
        lines.append(
            f"| {r['noise']} noise, {r['n_antennas']} antennas | {r['raw_mm']:.1f} "
            f"| {r['paper_filter_mm']:.1f} | {r['paper_mode_mean_abs_diff_mm']:.1f} "
            f"| {r['tuned_mm']:.1f} | {'yes' if r['tuned_wins'] else 'no'} |" + cells
        )
    lines.append("")
    for m in ("tuned", *modes):
        wins = sum(r[f"{m}_wins"] for r in rows)
        lines.append(
            f"{m} at or below min(raw, the paper's filter) in {wins} of {len(rows)} recordings"
        )
    return "\n".join(lines)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--recordings", type=Path, default=RECORDINGS, help="folder of the CSVs")
    p.add_argument("--out", type=Path, help="also write the rows, with provenance, as JSON")
    p.add_argument("--modes", nargs="*", choices=MODES, default=[], help="columns beside tuned")
    args = p.parse_args()
    modes = tuple(args.modes)
    recs = recordings(args.recordings)
    if not recs:
        print(f"no recordings in {args.recordings}")
        return 1
    area = arena_area()
    rows = [row(rec, area, modes) for rec in recs]
    print(table(rows, modes))
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        report = {"provenance": provenance(sys.argv), "rows": rows}
        args.out.write_text(json.dumps(report, indent=2) + "\n")
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
