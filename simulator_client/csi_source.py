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
Blockage events (:mod:`simulator_client.blockage`) can only be synthesised by the channel:
measured frames carry whatever stood in the room when they were taken.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np

from csi.blockage import Blocker
from csi.channel import ChannelModel
from csi.features import to_features
from csi.geometry import ArrayName, antenna_indices, grid_positions_mm
from csi.noise import PolarNoise
from csi.paper import ANTENNA_COUNTS
from csi.paper import RATES_HZ as PAPER_RATES_HZ
from csi.store import CsiStore
from csi.tidy import header
from simulator_client.blockage import BlockerSets, is_blocked, los_power, runs_of_equal
from simulator_client.route import Route


class CsiSource(Protocol):
    """Anything that gives complex CSI [N, A, 100] at positions [N, 2] (mm), with the blockers
    standing in the room at each frame when it can synthesise them."""

    @property
    def array(self) -> ArrayName: ...

    def csi(
        self,
        xy_mm: np.ndarray,
        n_antennas: int,
        rng: np.random.Generator,
        blockers: BlockerSets | None = None,
    ) -> np.ndarray: ...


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

    def csi(
        self,
        xy_mm: np.ndarray,
        n_antennas: int,
        rng: np.random.Generator,
        blockers: BlockerSets | None = None,
    ) -> np.ndarray:
        """Complex mean over each position's neighbours (``rng`` unused: the data is measured)."""
        if blockers is not None and any(blockers):
            raise ValueError(
                "blockage cannot be synthesised from measured frames (--csi dataset): the store "
                "holds what the array received, with nobody in the way; use --csi channel"
            )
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

    def csi(
        self,
        xy_mm: np.ndarray,
        n_antennas: int,
        rng: np.random.Generator,
        blockers: BlockerSets | None = None,
    ) -> np.ndarray:
        """The frames at ``xy_mm``, each with its ``blockers``: consecutive frames with the same
        ones in one evaluation, in frame order, so that ``rng`` draws each frame's noise as it
        would without them (frames with nobody in the way are then the unblocked ones)."""
        columns = list(antenna_indices(self.model.array, n_antennas))
        xy = np.asarray(xy_mm, dtype=np.float64)
        sets: Sequence[tuple[Blocker, ...]] = [()] * len(xy) if blockers is None else blockers
        if len(sets) != len(xy):
            raise ValueError(f"{len(sets)} blocker sets for {len(xy)} frames")
        parts = [
            self.model.csi(xy[a:b], rng, blockers=sets[a])[:, columns]
            for a, b in runs_of_equal(sets)
        ]
        return np.concatenate(parts) if parts else self.model.csi(xy, rng)[:, columns]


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

    The store stands in for the training partition: on a dense grid its extremes hardly depend
    on which share of it is taken (docs/decisions/003-training-defaults.md), and sampling bounds
    the cost on the 252k-row store.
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
    #: [F] line-of-sight power relative to the unblocked one (mean over the antennas used).
    los_power: np.ndarray | None = None

    @property
    def blocked(self) -> np.ndarray | None:
        """[F] bool: the frames the blockage blocked (None: no blockage in this run)."""
        return None if self.los_power is None else is_blocked(self.los_power)

    def __len__(self) -> int:
        return len(self.steps)


def route_frames(
    route: Route,
    source: CsiSource,
    n_antennas: int,
    noise: PolarNoise | None,
    rate_hz: float | None,
    rng: np.random.Generator,
    noise_rng: np.random.Generator | None = None,
    blockers: BlockerSets | None = None,
) -> RouteFrames:
    """Subsample the route, take each frame's CSI from ``source`` and add the polar noise.

    ``rng`` draws the CSI's own measurement noise (channel mode), ``noise_rng`` (default: the
    same generator) the polar noise: separate generators keep the clean frames identical
    across noise levels. ``blockers``: those standing in the room at each of the route's steps
    (None: no blockage, and no line-of-sight power in the frames).
    """
    if n_antennas not in ANTENNA_COUNTS:
        raise ValueError(f"antenna count must be one of {ANTENNA_COUNTS}, got {n_antennas}")
    steps = frame_steps(route, rate_hz)
    sets = None if blockers is None else [blockers[k] for k in steps]
    features = to_features(source.csi(route.xy_mm[steps], n_antennas, rng, sets), "polar")
    if noise is not None:
        features = noise(features, rng if noise_rng is None else noise_rng)
    return RouteFrames(
        steps=steps,
        t_s=route.t_s[steps],
        xy_m=route.xy_m[steps],
        features=features,
        n_antennas=n_antennas,
        los_power=None
        if sets is None
        else los_power(route.xy_m[steps], sets, source.array, n_antennas),
    )


@dataclass(frozen=True)
class SourceSetup:
    """What a run needs from the CLI's choices: a CSI source and a noise model per cell."""

    source: CsiSource
    noise: Callable[[int, str], PolarNoise]
    description: str
    range_description: str


def open_source(
    kind: str, store_path: Path | None, array: ArrayName = "ULA", seed: int = 0
) -> SourceSetup:
    """``channel`` or ``dataset`` CSI; the noise's modulus range from the store when given.

    Without a store, channel frames over the four squares (100 mm grid, with the measurement's
    noise) stand in for the training data the range is fitted on.
    """
    store = CsiStore.open(store_path) if store_path is not None else None
    if store is not None and store.array != array:
        raise ValueError(f"store {store_path} holds the {store.array} array, not the {array}")
    ranges: dict[int, tuple[float, float]] = {}

    def modulus_range(n_antennas: int) -> tuple[float, float]:
        if n_antennas not in ranges:
            if store is not None:
                ranges[n_antennas] = fit_noise(store, n_antennas, "none", seed=seed).modulus_range
            else:
                model = ChannelModel(array)
                grid = grid_positions_mm(100.0)
                h = ChannelCsi(model).csi(grid, n_antennas, np.random.default_rng(seed))
                ranges[n_antennas] = PolarNoise.fit(to_features(h)).modulus_range
        return ranges[n_antennas]

    def noise(n_antennas: int, level: str) -> PolarNoise:
        return PolarNoise(modulus_range(n_antennas), level)

    if kind == "dataset":
        if store is None:
            raise ValueError("--csi dataset needs --store: the grid the route's CSI comes from")
        source: CsiSource = DatasetCsi(store)
        what = (
            f"the paper's procedure: complex mean of the >= 9 nearest grid positions of the "
            f"store {store.path} ({store.manifest.get('source', '?')} data, {len(store):,} "
            f"positions)"
        )
    elif kind == "channel":
        source = ChannelCsi(ChannelModel(array))
        what = (
            "SYNTHETIC: the csi channel model evaluated exactly at each continuous route "
            "position (never on the training grid), with its measurement noise and quantisation"
        )
    else:
        raise ValueError(f"unknown CSI source {kind!r}; expected 'channel' or 'dataset'")
    where = f"the store {store.path}" if store is not None else "channel frames (100 mm grid)"
    return SourceSetup(source, noise, what, f"fitted on {where} per antenna count")


def write_route_csv(path: Path, frames: RouteFrames) -> None:
    """A route's frames as the paper's tidy table (``A1S1Mod, ..., PositionX, PositionY`` mm)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    table = np.concatenate([frames.features, 1000.0 * frames.xy_m], axis=1)
    np.savetxt(
        path,
        table,
        fmt="%.9g",
        delimiter=",",
        header=",".join(header(frames.n_antennas)),
        comments="",
    )
