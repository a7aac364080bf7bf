"""The paper's recorded TC1 results (../shared) replayed through our filters.

Each file holds the paper's HyNN predictions along the 24 s straight route with the truth and
the paper's own filter output. Frames are timestamped evenly over the route (frame i at
(i + 1) * 24 s / N, the pose at 0 s); ``paper`` mode must reproduce the recorded filter, and the
tuned filter must do at least as well as both the raw predictions and the paper's filter in at
least 12 of the 16 files. Skipped when ../shared is absent.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np
import pytest

from csi import paper
from service.area import Area
from service.kalman import KalmanConfig, TrackFilter
from simulator_client.world import load_arena, load_case

RECORDINGS = Path(__file__).resolve().parents[2].parent / "shared/data/paper-routes/TC1"
FILES = sorted(RECORDINGS.glob("TC1__*_predictions_ULA*.csv")) if RECORDINGS.is_dir() else []
pytestmark = pytest.mark.skipif(len(FILES) != 16, reason="../shared TC1 recordings not present")
ROUTE_S = 24.0
#: The tuned filter as the experiment runs it: a robot that starts at rest (0.1 m/s).
TUNED = KalmanConfig(initial_speed_std=0.1)


def _load(path: Path) -> dict[str, np.ndarray]:
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))

    def xy(name: str) -> np.ndarray:
        return np.array([[float(r[name + "X"]), float(r[name + "Y"])] for r in rows]) / 1000.0

    return {"real": xy("Real"), "predicted": xy("Predicted"), "kalman": xy("Kalman")}


def _antennas(path: Path) -> int:
    return int(path.stem.rsplit("ULA", 1)[1])


def _replay(path: Path, config: KalmanConfig, area: Area | None = None) -> np.ndarray:
    data = _load(path)
    n = _antennas(path)
    # The bundle's validation covariance stands in as the paper's Table 2 error: a 2-D Gaussian
    # of per-axis sigma has a mean Euclidean error of sigma * sqrt(pi / 2).
    sigma_m = paper.TEST_MEAN_ERROR_MM[n] / 1000.0 / math.sqrt(math.pi / 2)
    f = TrackFilter(config, sigma_m**2 * np.eye(2), area=area)
    start = load_case("TC1").start
    f.set_pose([start.x, start.y], t=0.0)
    frames = len(data["predicted"])
    return np.array(
        [f.step(z, (i + 1) * ROUTE_S / frames).x[:2] for i, z in enumerate(data["predicted"])]
    )


def _mean_error_mm(estimate: np.ndarray, real: np.ndarray) -> float:
    return float(1000.0 * np.linalg.norm(estimate - real, axis=1).mean())


@pytest.mark.parametrize("path", FILES, ids=[p.stem for p in FILES])
def test_paper_mode_reproduces_the_recorded_filter(path: Path) -> None:
    data = _load(path)
    ours = _replay(path, KalmanConfig(mode="paper"))
    mad_mm = 1000.0 * float(np.abs(ours - data["kalman"]).mean())
    assert mad_mm <= 15.0, f"{path.name}: {mad_mm:.1f} mm from the recorded KalmanX/Y"
    # and the recorded figures are the paper's Table 3
    noise = {"no": "none"}.get(level := path.name.split("__")[1].split("_")[0].lower(), level)
    table = paper.paper_mean_error("TC1", noise, True, _antennas(path))
    assert _mean_error_mm(data["kalman"], data["real"]) == pytest.approx(table, abs=0.01)


def test_tuned_filter_at_or_below_raw_and_paper_in_12_of_16() -> None:
    arena = load_arena()
    area = Area.box(arena.free_x[0], arena.free_y[0], arena.free_x[1], arena.free_y[1])
    wins, lines = 0, []
    for path in FILES:
        data = _load(path)
        tuned = _mean_error_mm(_replay(path, TUNED, area), data["real"])
        raw = _mean_error_mm(data["predicted"], data["real"])
        recorded = _mean_error_mm(data["kalman"], data["real"])
        wins += tuned <= min(raw, recorded)
        lines.append(f"{path.stem}: tuned {tuned:.1f}, raw {raw:.1f}, paper {recorded:.1f}")
    assert wins >= 12, "\n".join(lines)
