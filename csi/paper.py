"""The discrete facts the paper fixed, and its published figures (Ballesteros-Jerez et al.).

One home for them, numpy-free, so that the CLIs (which must load without numpy) and the tests
read the same values as the code. The figures were measured on the REAL KU Leuven ULA data, in
Webots, with the paper's own models and filter; reports print them beside ours (synthetic data
unless stated), never in their place.
"""

from __future__ import annotations

from typing import Literal

#: The dataset's three arrays (uniform linear, uniform rectangular, distributed).
ArrayName = Literal["ULA", "URA", "DIS"]
ARRAY_NAMES: tuple[ArrayName, ...] = ("ULA", "URA", "DIS")

#: The paper's antenna subsets: how many of the 64 elements a model sees.
ANTENNA_COUNTS: tuple[int, ...] = (8, 16, 32, 64)

#: The paper's noise levels: standard deviation as a fraction of each feature kind's range.
NOISE_LEVELS: dict[str, float] = {"none": 0.0, "low": 0.10, "medium": 0.20, "high": 0.30}

#: The paper's three test cases (routes through the worlds of the same names).
CASES: tuple[str, ...] = ("TC1", "TC2", "TC3")

#: The paper's Kalman filter: constant velocity, state (x, y, vx, vy) in mm, no gate.
KALMAN_P0_DIAG: tuple[float, float, float, float] = (0.0, 0.0, 1000.0, 1000.0)
KALMAN_Q_SCALE = 0.5  # Q = 0.5 I
KALMAN_R_SCALE = 40.0  # R = 40 I (mm^2)
#: The filter's own time step; the simulator stepped at 0.086 s and the filter predicted once
#: per step with this dt (a mismatch its recorded output reflects).
KALMAN_DT_S = 0.016
SIMULATOR_STEP_S = 0.086

#: Table 2: HyNN mean error (mm) on the test partition, per antenna count.
TEST_MEAN_ERROR_MM: dict[int, float] = {8: 164.98, 16: 137.37, 32: 104.53, 64: 49.66}

#: Tables 3-5: mean error (mm), [case][(noise level, Kalman filter on)] -> (8, 16, 32, 64 antennas).
ROUTE_MEAN_ERROR_MM: dict[str, dict[tuple[str, bool], tuple[float, float, float, float]]] = {
    "TC1": {
        ("none", False): (162.32, 128.71, 82.12, 40.75),
        ("none", True): (124.64, 95.76, 59.12, 31.90),
        ("low", False): (179.73, 133.99, 80.89, 37.68),
        ("low", True): (106.71, 93.02, 54.68, 26.15),
        ("medium", False): (247.50, 169.53, 85.10, 42.18),
        ("medium", True): (126.00, 109.15, 62.02, 24.81),
        ("high", False): (381.23, 186.51, 96.47, 45.20),
        ("high", True): (272.25, 108.90, 76.46, 25.80),
    },
    "TC2": {
        ("none", False): (150.27, 114.05, 83.10, 42.91),
        ("none", True): (131.29, 109.45, 83.37, 49.91),
        ("low", False): (171.45, 128.37, 81.86, 46.51),
        ("low", True): (124.64, 113.34, 80.84, 52.06),
        ("medium", False): (317.36, 169.10, 79.68, 48.66),
        ("medium", True): (230.48, 125.45, 77.19, 51.37),
        ("high", False): (376.77, 221.48, 91.70, 57.88),
        ("high", True): (279.60, 173.77, 86.66, 53.05),
    },
    "TC3": {
        ("none", False): (156.40, 112.08, 61.94, 35.56),
        ("none", True): (146.55, 109.69, 65.43, 49.44),
        ("low", False): (204.78, 133.62, 60.72, 37.84),
        ("low", True): (144.82, 104.60, 61.09, 51.19),
        ("medium", False): (360.67, 166.89, 66.14, 41.46),
        ("medium", True): (226.89, 131.77, 59.42, 53.19),
        ("high", False): (387.21, 198.17, 81.60, 46.75),
        ("high", True): (236.75, 121.70, 66.76, 51.01),
    },
}

#: Path lengths the paper reports for its routes, mm.
PATH_LENGTH_MM: dict[str, float] = {"TC1": 1429.0, "TC2": 1880.0, "TC3": 1779.0}

#: The prediction rates (frames/s) the paper sampled its routes at.
RATES_HZ: dict[int, float] = {8: 5.0, 16: 4.0, 32: 4.0, 64: 3.0}


def paper_mean_error(case: str, noise: str, kalman: bool, n_antennas: int) -> float | None:
    """The paper's figure for one cell, or None where it has none."""
    row = ROUTE_MEAN_ERROR_MM.get(case, {}).get((noise, kalman))
    if row is None or n_antennas not in ANTENNA_COUNTS:
        return None
    return row[ANTENNA_COUNTS.index(n_antennas)]
