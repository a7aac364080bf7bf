"""CSI along a route: where the robot is -> the frame its receiver would report.

Two sources:

- :class:`DatasetCsi`, the paper's procedure: the mean CSI of at least nine nearest grid
  positions of a store, the search radius grown from 5 mm in 5 mm steps until nine are inside.
  The complex values are averaged and only then turned into modulus and argument: averaging
  wrapped arguments (as the paper's authors did) corrupts the phase near +-pi.
- :class:`ChannelCsi`: the synthetic channel of :mod:`csi.channel` evaluated exactly at the
  continuous position, never on the training grid: an honest test of generalisation (but only
  meaningful for models trained on that same synthetic channel).

Then :func:`route_frames` subsamples to a prediction rate and adds the paper's polar noise.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from csi.channel import ChannelModel
from csi.features import to_features
from csi.geometry import ANTENNA_COUNTS, ArrayName, antenna_indices
from csi.noise import PolarNoise
from csi.store import CsiStore
from simulator_client.route import Route

#: The paper's prediction rates (frames/s) per antenna count, from its latency box plot.
PAPER_RATES_HZ: dict[int, float] = {8: 5.0, 16: 4.0, 32: 4.0, 64: 3.0}


class CsiSource(Protocol):
    """Anything that gives complex CSI [N, A, 100] at positions [N, 2] (mm)."""

    array: ArrayName

    def csi(self, xy_mm: np.ndarray, n_antennas: int, rng: np.random.Generator) -> np.ndarray: ...


class DatasetCsi:
    """The paper's association: mean of the >= ``min_neighbours`` nearest grid points' CSI."""

    def __init__(
        self, store: CsiStore, min_neighbours: int = 9, initial_radius_mm: float = 5.0
    ) -> None:
        if min_neighbours < 1 or min_neighbours > len(store):
            raise ValueError(f"need 1 <= min_neighbours <= {len(store)}, got {min_neighbours}")
        if not initial_radius_mm > 0:
            raise ValueError(f"initial radius must be positive, got {initial_radius_mm}")
        self.store = store
        self.array: ArrayName = store.array
        self.min_neighbours = min_neighbours
        self.initial_radius_mm = initial_radius_mm
        self._grid = np.asarray(store.xy_mm, dtype=np.float64)

    def radius_mm(self, distances_mm: np.ndarray) -> float:
        """The grown radius: the first of r0, 2 r0, 3 r0, ... holding ``min_neighbours`` points."""
        kth = np.partition(distances_mm, self.min_neighbours - 1)[self.min_neighbours - 1]
        steps = max(1.0, np.ceil(kth / self.initial_radius_mm - 1e-9))
        return float(steps * self.initial_radius_mm)

    def neighbours(self, xy_mm: np.ndarray) -> list[np.ndarray]:
        """Store rows (sorted) averaged for each position [N, 2] (mm)."""
        out = []
        for p in np.asarray(xy_mm, dtype=np.float64).reshape(-1, 2):
            d = np.hypot(self._grid[:, 0] - p[0], self._grid[:, 1] - p[1])
            out.append(np.flatnonzero(d <= self.radius_mm(d) + 1e-9))
        return out

    def csi(self, xy_mm: np.ndarray, n_antennas: int, rng: np.random.Generator) -> np.ndarray:
        """Complex mean over each position's neighbours (``rng`` unused: the data is measured)."""
        rows = self.neighbours(xy_mm)
        return np.stack([self.store.frames(r, n_antennas).mean(axis=0) for r in rows]).astype(
            np.complex64
        )


@dataclass
class ChannelCsi:
    """The synthetic channel at the exact position, with the measurement's AWGN and quantisation."""

    model: ChannelModel

    @property
    def array(self) -> ArrayName:
        return self.model.array

    def csi(self, xy_mm: np.ndarray, n_antennas: int, rng: np.random.Generator) -> np.ndarray:
        columns = list(antenna_indices(self.model.array, n_antennas))
        return self.model.csi(np.asarray(xy_mm, dtype=np.float64), rng)[:, columns]


def frame_steps(route: Route, rate_hz: float | None) -> np.ndarray:
    """Indices of the steps a receiver at ``rate_hz`` reports (None: every step).

    Frame ``j`` is due at ``j / rate``; it carries the latest step at or before then.
    """
    if rate_hz is None:
        return np.arange(len(route))
    if not rate_hz > 0:
        raise ValueError(f"rate must be positive, got {rate_hz}")
    due = np.arange(0.0, route.t_s[-1] + 1e-9, 1.0 / rate_hz)
    return np.unique(np.floor(due / route.dt + 1e-9).astype(int))


def rate_for(n_antennas: int, rate: str | float | None) -> float | None:
    """``"paper"`` -> the paper's rate for the antenna count; ``"every"``/None -> every step."""
    if rate is None or rate == "every":
        return None
    if rate == "paper":
        if n_antennas not in PAPER_RATES_HZ:
            raise ValueError(f"the paper has no rate for {n_antennas} antennas")
        return PAPER_RATES_HZ[n_antennas]
    return float(rate)


def fit_noise(
    store: CsiStore,
    n_antennas: int,
    level: str | float,
    max_rows: int = 4096,
    seed: int = 0,
    chunk: int = 512,
) -> PolarNoise:
    """The paper's noise with its modulus range taken from (a seeded sample of) a store.

    The store stands in for the training partition: its extremes over 85 % or 100 % of a dense
    grid are the same to a few per mille, and sampling bounds the cost on the 252k-row store.
    """
    n = len(store)
    rows = (
        np.arange(n)
        if n <= max_rows
        else np.sort(np.random.default_rng(seed).choice(n, max_rows, replace=False))
    )
    ranges = [
        PolarNoise.fit(store.features(rows[i : i + chunk], n_antennas)).modulus_range
        for i in range(0, len(rows), chunk)
    ]
    return PolarNoise((min(r[0] for r in ranges), max(r[1] for r in ranges)), level)


@dataclass(frozen=True)
class RouteFrames:
    """The frames of one run: what the robot sends, and the truth to score it against."""

    steps: np.ndarray  # [F] indices into the route
    t_s: np.ndarray  # [F] simulated timestamps
    xy_m: np.ndarray  # [F, 2] true positions
    features: np.ndarray  # [F, A * 200] float32 polar features, noisy
    n_antennas: int

    def __len__(self) -> int:
        return len(self.steps)


def route_frames(
    route: Route,
    source: CsiSource,
    n_antennas: int,
    noise: PolarNoise | None,
    rate_hz: float | None,
    rng: np.random.Generator,
) -> RouteFrames:
    """Subsample the route, take each frame's CSI from ``source`` and add the polar noise."""
    if n_antennas not in ANTENNA_COUNTS:
        raise ValueError(f"antenna count must be one of {ANTENNA_COUNTS}, got {n_antennas}")
    steps = frame_steps(route, rate_hz)
    features = to_features(source.csi(route.xy_mm[steps], n_antennas, rng), "polar")
    if noise is not None:
        features = noise(features, rng)
    return RouteFrames(
        steps=steps,
        t_s=route.t_s[steps],
        xy_m=route.xy_m[steps],
        features=features,
        n_antennas=n_antennas,
    )
