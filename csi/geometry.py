"""Geometry and radio facts of the KU Leuven "Ultra Dense Indoor MaMIMO CSI" dataset.

Everything here is in the dataset's own frame and units: millimetres, x along the ULA, y away
from it (towards the users), z up. Antenna positions are transcribed from the dataset's
``antenna_positions.npy`` files (tests compare them when ``../shared`` is present).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from csi.paper import ARRAY_NAMES, ArrayName

#: Radio facts of the measurement campaign.
CENTRE_FREQUENCY_HZ = 2.61e9
BANDWIDTH_HZ = 20e6
N_SUBCARRIERS = 100
SUBCARRIER_SPACING_HZ = BANDWIDTH_HZ / N_SUBCARRIERS  # 200 kHz
N_ANTENNAS = 64
SPEED_OF_LIGHT_M_S = 299_792_458.0

#: Antenna pitch of every sub-array, mm.
PITCH_MM = 70.0

#: The four 1.25 m x 1.25 m squares the users were moved over (mm, inclusive bounds).
SQUARES_MM: tuple[tuple[tuple[float, float], tuple[float, float]], ...] = (
    ((-1437.0, -187.0), (1155.0, 2405.0)),
    ((107.0, 1357.0), (1155.0, 2405.0)),
    ((-1437.0, -187.0), (2779.0, 4029.0)),
    ((107.0, 1357.0), (2779.0, 4029.0)),
)
#: Grid pitch of the real dataset (251 x 251 points per square, 252,004 in all).
DATASET_GRID_MM = 5.0
DATASET_N_POSITIONS = 252_004


def subcarrier_frequencies_hz() -> np.ndarray:
    """Centre frequencies of the 100 subcarriers, ascending, symmetric about 2.61 GHz."""
    k = np.arange(N_SUBCARRIERS) - (N_SUBCARRIERS - 1) / 2
    return CENTRE_FREQUENCY_HZ + k * SUBCARRIER_SPACING_HZ


def _ula_positions() -> np.ndarray:
    x = 2205.0 - PITCH_MM * np.arange(N_ANTENNAS)  # index 0 at +2205 mm
    return np.stack([x, np.zeros(N_ANTENNAS), np.full(N_ANTENNAS, 1000.0)], axis=1)


def _ura_positions() -> np.ndarray:
    # 8 x 8 in the x-z plane, row-major: rows from z = 1280 down to 790, columns x = -175..315.
    cols = -175.0 + PITCH_MM * np.arange(8)
    rows = 1280.0 - PITCH_MM * np.arange(8)
    xx, zz = np.meshgrid(cols, rows)
    return np.stack([xx.ravel(), np.zeros(64), zz.ravel()], axis=1)


#: DIS: eight 8-element ULAs around the area, each as (first element x, y, unit step direction).
_D = 1.0 / np.sqrt(2.0)
_DIS_SEGMENTS: tuple[tuple[float, float, float, float], ...] = (
    (245.0, 0.0, -1.0, 0.0),
    (-1525.75883861, 649.75883861, -_D, _D),
    (-2522.0, 2317.0, 0.0, 1.0),
    (-1872.24116139, 4127.75883861, _D, _D),
    (-245.0, 5124.0, 1.0, 0.0),
    (1525.75883861, 4474.24116139, _D, -_D),
    (2522.0, 2807.0, 0.0, -1.0),
    (1872.24116139, 996.24116139, -_D, -_D),
)


def _dis_positions() -> np.ndarray:
    k = PITCH_MM * np.arange(8)
    rows = [
        np.stack([x0 + dx * k, y0 + dy * k, np.full(8, 1000.0)], axis=1)
        for x0, y0, dx, dy in _DIS_SEGMENTS
    ]
    return np.concatenate(rows, axis=0)


def _dis_normals() -> np.ndarray:
    # Each sub-array faces the middle of the user area: the in-plane perpendicular to its
    # step direction that points inwards.
    centre = np.array([0.0, 2562.0])
    normals = []
    for x0, y0, dx, dy in _DIS_SEGMENTS:
        n = np.array([dy, -dx])
        mid = np.array([x0 + dx * 3.5 * PITCH_MM, y0 + dy * 3.5 * PITCH_MM])
        if np.dot(centre - mid, n) < 0:
            n = -n
        normals.append(np.tile([n[0], n[1], 0.0], (8, 1)))
    return np.concatenate(normals, axis=0)


@dataclass(frozen=True)
class ArrayGeometry:
    """A 64-element base-station array: positions (mm) and each element's broadside normal."""

    name: ArrayName
    positions_mm: np.ndarray  # (64, 3)
    normals: np.ndarray  # (64, 3) unit vectors


def array_geometry(name: ArrayName) -> ArrayGeometry:
    """The geometry of one of the dataset's three array configurations."""
    if name == "ULA":
        pos, normals = _ula_positions(), np.tile([0.0, 1.0, 0.0], (64, 1))
    elif name == "URA":
        pos, normals = _ura_positions(), np.tile([0.0, 1.0, 0.0], (64, 1))
    elif name == "DIS":
        pos, normals = _dis_positions(), _dis_normals()
    else:
        raise ValueError(f"unknown array {name!r}; expected one of {', '.join(ARRAY_NAMES)}")
    return ArrayGeometry(name=name, positions_mm=pos, normals=normals)


def _r(a: int, b: int) -> list[int]:
    return list(range(a, b + 1))


#: The paper's antenna subsets (indices into the 64 elements), per array and antenna count.
ANTENNA_SUBSETS: dict[ArrayName, dict[int, tuple[int, ...]]] = {
    "ULA": {
        8: tuple(_r(28, 35)),
        16: tuple(_r(24, 39)),
        32: tuple(_r(16, 47)),
        64: tuple(range(64)),
    },
    "URA": {
        8: (26, 27, 28, 29, 34, 35, 36, 37),
        16: tuple(_r(18, 21) + _r(26, 29) + _r(34, 37) + _r(42, 45)),
        32: tuple(_r(10, 13) + _r(17, 22) + _r(25, 30) + _r(33, 38) + _r(41, 46) + _r(50, 53)),
        64: tuple(range(64)),
    },
    "DIS": {
        8: tuple(3 + 8 * k for k in range(8)),
        16: (3, 4, 11, 12, 19, 20, 27, 28, 35, 36, 43, 44, 51, 52, 59, 60),
        32: tuple(
            _r(2, 5)
            + _r(10, 13)
            + _r(18, 21)
            + _r(26, 29)
            + _r(34, 37)
            + _r(42, 45)
            + _r(50, 53)
            + _r(58, 61)
        ),
        64: tuple(range(64)),
    },
}


def antenna_indices(array: ArrayName, n_antennas: int) -> tuple[int, ...]:
    """The paper's subset of ``n_antennas`` elements of ``array`` (8, 16, 32 or 64)."""
    try:
        subsets = ANTENNA_SUBSETS[array]
    except KeyError:
        raise ValueError(
            f"unknown array {array!r}; expected one of {', '.join(ARRAY_NAMES)}"
        ) from None
    if n_antennas not in subsets:
        raise ValueError(
            f"no {array} subset of {n_antennas} antennas; expected one of {sorted(subsets)}"
        )
    return subsets[n_antennas]


def grid_positions_mm(pitch_mm: float = 10.0) -> np.ndarray:
    """User positions (N, 2) on a regular grid over the four squares, square by square, row-major.

    At 5 mm this is the dataset's 4 x 251 x 251 = 252,004 positions.
    """
    if not pitch_mm > 0:
        raise ValueError(f"grid pitch must be positive, got {pitch_mm}")
    blocks = []
    for (x0, x1), (y0, y1) in SQUARES_MM:
        nx = int(np.floor((x1 - x0) / pitch_mm + 1e-9)) + 1
        ny = int(np.floor((y1 - y0) / pitch_mm + 1e-9)) + 1
        xs = x0 + pitch_mm * np.arange(nx)
        ys = y0 + pitch_mm * np.arange(ny)
        xx, yy = np.meshgrid(xs, ys, indexing="ij")
        blocks.append(np.stack([xx.ravel(), yy.ravel()], axis=1))
    return np.concatenate(blocks, axis=0)


def in_area(positions_mm: np.ndarray, area_mm: tuple[float, float, float, float]) -> np.ndarray:
    """Boolean mask: which (x, y) positions lie in the box (x min, x max, y min, y max), mm."""
    x0, x1, y0, y1 = area_mm
    if not (x0 < x1 and y0 < y1):
        raise ValueError(f"area {area_mm} is not (x min, x max, y min, y max) with min < max")
    p = np.asarray(positions_mm, dtype=float)
    return (p[:, 0] >= x0) & (p[:, 0] <= x1) & (p[:, 1] >= y0) & (p[:, 1] <= y1)


def in_squares(positions_mm: np.ndarray, margin_mm: float = 0.0) -> np.ndarray:
    """Boolean mask: which (x, y) positions lie inside one of the four squares (grown by margin)."""
    p = np.asarray(positions_mm, dtype=float)
    inside = np.zeros(len(p), dtype=bool)
    for (x0, x1), (y0, y1) in SQUARES_MM:
        inside |= (
            (p[:, 0] >= x0 - margin_mm)
            & (p[:, 0] <= x1 + margin_mm)
            & (p[:, 1] >= y0 - margin_mm)
            & (p[:, 1] <= y1 + margin_mm)
        )
    return inside
