"""Data preparation: one antenna count of a store, its split, and the target scaler.

Features stay raw (what a client sends): every transform the networks need is fitted on the
training rows by :mod:`model_export.train.build` and lives inside the exported graph.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from csi.features import FEATURE_LAYOUTS, FeatureLayout
from csi.paper import ANTENNA_COUNTS
from csi.store import CsiStore
from csi.synthesis import clear_store_manifest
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
    #: A store with people in it, its training rows the clear ones alone: the rows of the store
    #: made without people, so that what was trained on that store is reused here.
    clear_training: bool = False

    @property
    def n_features(self) -> int:
        return int(self.x.shape[1])

    @property
    def target_span_mm(self) -> np.ndarray:
        return 1.0 / self.target_scaler.scale

    @property
    def training_manifest(self) -> dict[str, Any]:
        """The manifest of the store whose rows the training sees."""
        clear = clear_store_manifest(self.store.manifest) if self.clear_training else None
        return clear or self.store.manifest


def prepare(
    store: CsiStore,
    n_antennas: int,
    *,
    split: SplitName = "random",
    seed: int = 0,
    layout: FeatureLayout = "polar",
    progress: bool = False,
    clear_training: bool = False,
) -> Prepared:
    """``clear_training``: a store with people in it trains on its clear rows alone (its blocked
    rows are still scored apart), so that a bundle of the store without people fits it."""
    if n_antennas not in ANTENNA_COUNTS:
        raise ValueError(f"n_antennas must be one of {ANTENNA_COUNTS}, got {n_antennas}")
    if layout not in FEATURE_LAYOUTS:
        raise ValueError(f"unknown feature layout {layout!r}")
    blockage = store.manifest.get("blockage")
    if clear_training and clear_store_manifest(store.manifest) is None:
        raise ValueError(
            f"{store.path} is not a store with people in it whose clear rows carry their "
            "checksums (hynn data synth --blockage-share), so it has no clear training rows"
        )
    start = time.perf_counter()
    x = load_features(store, n_antennas, layout, progress=progress)
    xy = np.asarray(store.xy_mm, dtype=np.float64)
    if blockage:  # clear rows first, then blocked ones at some of the same positions
        clear = int(blockage["clear_rows"])
        parts = with_blocked_twins(
            make_split(xy[:clear], split, seed), xy, clear, train_on_blocked=not clear_training
        )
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
        clear_training=clear_training,
    )
