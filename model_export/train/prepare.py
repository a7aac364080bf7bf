"""Data preparation: one antenna count of a store, its split, and the target scaler.

Features stay raw (what a client sends): every transform the networks need is fitted on the
training rows by :mod:`model_export.train.build` and lives inside the exported graph.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from csi.features import FEATURE_LAYOUTS, FeatureLayout
from csi.paper import ANTENNA_COUNTS
from csi.store import CsiStore
from model_export.train.data import (
    MinMaxFit,
    Split,
    SplitName,
    load_features,
    make_split,
    with_blocked_twins,
)


@dataclass
class Prepared:
    """One antenna count of a store, split (the target scaler is fitted on train rows only)."""

    store: CsiStore
    n_antennas: int
    layout: FeatureLayout
    split: Split
    x: np.ndarray  # raw features, float32 [N, F], in ``layout``
    y: np.ndarray  # scaled targets, float32 [N, 2]
    xy_mm: np.ndarray  # float64 [N, 2]
    target_scaler: MinMaxFit
    seconds: float

    @property
    def n_features(self) -> int:
        return int(self.x.shape[1])

    @property
    def target_span_mm(self) -> np.ndarray:
        return 1.0 / self.target_scaler.scale


def prepare(
    store: CsiStore,
    n_antennas: int,
    *,
    split: SplitName = "random",
    seed: int = 0,
    layout: FeatureLayout = "polar",
    progress: bool = False,
) -> Prepared:
    if n_antennas not in ANTENNA_COUNTS:
        raise ValueError(f"n_antennas must be one of {ANTENNA_COUNTS}, got {n_antennas}")
    if layout not in FEATURE_LAYOUTS:
        raise ValueError(f"unknown feature layout {layout!r}")
    start = time.perf_counter()
    x = load_features(store, n_antennas, layout, progress=progress)
    xy = np.asarray(store.xy_mm, dtype=np.float64)
    blockage = store.manifest.get("blockage")
    if blockage:  # clear rows first, then blocked ones at some of the same positions
        clear = int(blockage["clear_rows"])
        parts = with_blocked_twins(make_split(xy[:clear], split, seed), xy, clear)
    else:
        parts = make_split(xy, split, seed)
    target_scaler = MinMaxFit.fit(xy[parts.train])
    return Prepared(
        store=store,
        n_antennas=n_antennas,
        layout=layout,
        split=parts,
        x=x,
        y=target_scaler.transform(xy),
        xy_mm=xy,
        target_scaler=target_scaler,
        seconds=time.perf_counter() - start,
    )
