"""Splits and scalers: everything fitted here sees the training split only.

Two splits: the paper's random 85/10/5, and a spatial one that holds out whole blocks of the
grid, because on a 5-20 mm grid a random test point almost always has a training point a few
millimetres away, which flatters any fingerprinting method.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Literal

import numpy as np
from tqdm.auto import tqdm

from csi.features import FeatureLayout
from csi.geometry import SQUARES_MM
from csi.store import CsiStore

SplitName = Literal["random", "spatial"]
SPLITS: tuple[SplitName, ...] = ("random", "spatial")
#: Fractions of (train, validation, test) rows, as in the paper.
FRACTIONS = (0.85, 0.10, 0.05)
#: Side of the square blocks the spatial split holds out (a fifth of a 1.25 m square).
BLOCK_MM = 250.0


@dataclass(frozen=True)
class Split:
    """Row indices of a store for training, validation (early stopping, k, R) and test; in a
    store with blocked rows, ``train`` holds those of the training positions too, and the
    validation and test positions' blocked rows are kept apart."""

    name: SplitName
    seed: int
    train: np.ndarray
    val: np.ndarray
    test: np.ndarray
    val_blocked: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    test_blocked: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    train_blocked: int = 0

    def sizes(self) -> dict[str, int]:
        sizes = {"train": len(self.train), "val": len(self.val), "test": len(self.test)}
        if self.train_blocked or len(self.val_blocked) or len(self.test_blocked):
            sizes |= {
                "train_blocked": self.train_blocked,
                "val_blocked": len(self.val_blocked),
                "test_blocked": len(self.test_blocked),
            }
        return sizes

    @property
    def std_rows(self) -> np.ndarray:
        """The rows the std head is fitted and calibrated on: the validation positions, clear
        and blocked, so that a fix states the larger error of a frame whose line of sight
        went."""
        return np.concatenate([self.val, self.val_blocked])


def with_blocked_twins(
    split: Split, xy_mm: np.ndarray, clear_rows: int, *, train_on_blocked: bool = True
) -> Split:
    """``split`` of a store's clear rows (its first ``clear_rows``), with each blocked row after
    them in the part of the clear row at its position: the networks learn from the training
    positions' clear and blocked frames; validation (early stopping, the model's covariance)
    stays on clear rows, and the blocked validation and test rows are kept apart.
    ``train_on_blocked=False`` leaves the training rows clear, as the store without people
    would give them."""
    index = {tuple(p): i for i, p in enumerate(np.asarray(xy_mm)[:clear_rows])}
    twin_of = np.array([index[tuple(p)] for p in np.asarray(xy_mm)[clear_rows:]], dtype=np.int64)
    rows = np.arange(clear_rows, len(xy_mm))
    train_blocked = rows[np.isin(twin_of, split.train)] if train_on_blocked else rows[:0]
    return replace(
        split,
        train=np.sort(np.concatenate([split.train, train_blocked])),
        val_blocked=rows[np.isin(twin_of, split.val)],
        test_blocked=rows[np.isin(twin_of, split.test)],
        train_blocked=len(train_blocked),
    )


def _block_ids(xy_mm: np.ndarray, block_mm: float) -> np.ndarray:
    """An id per row: which square it lies in and which block of that square."""
    ids = np.full(len(xy_mm), -1, dtype=np.int64)
    per_side = int(np.ceil(1250.0 / block_mm)) + 1
    for s, ((x0, _), (y0, _)) in enumerate(SQUARES_MM):
        bx = np.floor((xy_mm[:, 0] - x0) / block_mm).astype(np.int64)
        by = np.floor((xy_mm[:, 1] - y0) / block_mm).astype(np.int64)
        inside = (bx >= 0) & (by >= 0) & (bx < per_side) & (by < per_side) & (ids < 0)
        ids[inside] = (s * per_side + bx[inside]) * per_side + by[inside]
    outside = ids < 0  # positions outside the squares: blocks of a plain grid
    if outside.any():
        g = np.floor(xy_mm[outside] / block_mm).astype(np.int64)
        ids[outside] = 1_000_000 + (g[:, 0] + 10_000) * 100_000 + g[:, 1] + 10_000
    return ids


def make_split(
    xy_mm: np.ndarray,
    kind: SplitName = "random",
    seed: int = 0,
    fractions: tuple[float, float, float] = FRACTIONS,
    block_mm: float = BLOCK_MM,
) -> Split:
    """Seeded split of rows; ``spatial`` assigns whole ``block_mm`` blocks to test, then val."""
    n = len(xy_mm)
    rng = np.random.default_rng(seed)
    if kind == "random":
        order = rng.permutation(n)
        n_test = max(1, round(fractions[2] * n))
        n_val = max(1, round(fractions[1] * n))
        test, val, train = order[:n_test], order[n_test : n_test + n_val], order[n_test + n_val :]
    elif kind == "spatial":
        ids = _block_ids(np.asarray(xy_mm, dtype=np.float64), block_mm)
        blocks, counts = np.unique(ids, return_counts=True)
        order = rng.permutation(len(blocks))
        cum = np.cumsum(counts[order])
        n_test = int(np.searchsorted(cum, fractions[2] * n)) + 1
        n_val = int(np.searchsorted(cum, (fractions[1] + fractions[2]) * n)) + 1 - n_test
        test_b = blocks[order[:n_test]]
        val_b = blocks[order[n_test : n_test + n_val]]
        test = np.flatnonzero(np.isin(ids, test_b))
        val = np.flatnonzero(np.isin(ids, val_b))
        train = np.flatnonzero(~np.isin(ids, np.concatenate([test_b, val_b])))
    else:
        raise ValueError(f"unknown split {kind!r}; expected one of {', '.join(SPLITS)}")
    if min(len(train), len(val), len(test)) == 0:
        raise ValueError(f"the {kind} split of {n} rows left an empty part; use more positions")
    return Split(kind, seed, np.sort(train), np.sort(val), np.sort(test))


@dataclass(frozen=True)
class MinMaxFit:
    """A min-max scaler as ``(x - shift) * scale`` (sklearn's ``data_min_``/``scale_``, no clip).

    Subtracting first makes a value equal to the training minimum exactly 0 in float32 on every
    backend: the TINTO count tests ``v > 0``, and with quantised CSI such values are common, so
    ``x * scale + offset`` (whose rounding depends on FMA use) let ONNX Runtime's thread count
    move predictions by tenths of a millimetre.
    """

    scale: np.ndarray
    shift: np.ndarray

    @classmethod
    def fit(cls, x: np.ndarray) -> MinMaxFit:
        lo = x.min(axis=0).astype(np.float64)
        span = x.max(axis=0).astype(np.float64) - lo
        span[span == 0.0] = 1.0  # constant columns map to 0, like sklearn
        scale = 1.0 / span
        return cls(scale=scale, shift=lo)

    def transform(self, x: np.ndarray) -> np.ndarray:
        shifted = np.asarray(x, dtype=np.float32) - self.shift.astype(np.float32)
        return (shifted * self.scale.astype(np.float32)).astype(np.float32)

    def inverse(self) -> MinMaxFit:
        return MinMaxFit(scale=1.0 / self.scale, shift=-self.shift * self.scale)


def load_features(
    store: CsiStore,
    n_antennas: int,
    layout: FeatureLayout = "polar",
    chunk: int = 2048,
    progress: bool = False,
) -> np.ndarray:
    """All feature rows of a store (float32 [N, F]), read in chunks from the memory map."""
    n = len(store)
    first = store.features(slice(0, min(chunk, n)), n_antennas, layout)
    out = np.empty((n, first.shape[1]), dtype=np.float32)
    out[: len(first)] = first
    starts = range(len(first), n, chunk)
    for start in tqdm(starts, desc="reading features", disable=not progress, leave=False):
        rows = slice(start, min(start + chunk, n))
        out[rows] = store.features(rows, n_antennas, layout)
    return out
