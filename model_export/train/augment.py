"""The paper's measurement noise (csi.noise) applied to training and test rows of any layout.

The simulator adds :class:`csi.noise.PolarNoise` to polar features before a client converts
them to the bundle's layout, so rows here get the same: to polar, noise, back to the layout.
Training draws the noise with torch's generator (seeded from the numpy one, so a resumed run
repeats), which is faster than numpy's; drawing is still most of a batch's augmentation, so an
epoch draws one pool (:class:`DrawPool`) and every batch reads it at a random offset
(docs/decisions/003-training-defaults.md).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np
import torch

from csi.features import FeatureLayout, convert_layout
from csi.noise import NOISE_LEVELS, PolarNoise, noise_fraction, perturb_polar
from model_export.train.prepare import Prepared

#: Training rows the modulus range is taken from (the extremes settle within a few per mille).
RANGE_ROWS = 4096
#: An epoch's pool holds the draws of this many batches (each batch reads one stretch of it).
POOL_BATCHES = 4


def modulus_range(x: np.ndarray, layout: FeatureLayout, rows: np.ndarray) -> tuple[float, float]:
    """The (min, max) modulus of some training rows: the scale of the paper's noise."""
    sample = np.sort(np.asarray(rows)[:: max(1, len(rows) // RANGE_ROWS)])
    return PolarNoise.fit(convert_layout(x[sample], layout, "polar")).modulus_range


def add_noise(
    x: np.ndarray,
    layout: FeatureLayout,
    noise: PolarNoise,
    rng: np.random.Generator,
) -> np.ndarray:
    """Rows of ``layout`` features with the paper's polar noise added (a new array)."""
    if noise.level in ("none", 0.0):
        return np.array(x, dtype=np.float32)
    noisy = noise(convert_layout(x, layout, "polar"), rng)
    return convert_layout(noisy, "polar", layout)


@dataclass(frozen=True)
class DrawPool:
    """Standard-normal draws that a whole epoch's batches read, each at a random offset.

    Each row's noise is still independent standard-normal draws, one per feature; rows share
    draws only shifted against each other (an offset is any element, not a multiple of a row)
    unless two offsets differ by a multiple of a row's length; and an epoch draws a few
    batches' worth instead of all of them.
    """

    values: np.ndarray

    @classmethod
    def draw(cls, size: int, rng: np.random.Generator) -> DrawPool:
        return cls(standard_normal((size,), rng))

    def take(self, shape: tuple[int, ...], rng: np.random.Generator) -> np.ndarray:
        """Draws of ``shape`` from a random offset (fresh ones if the pool is too small)."""
        n = math.prod(shape)
        if n > len(self.values):
            return standard_normal(shape, rng)
        start = int(rng.integers(0, len(self.values) - n + 1))
        return self.values[start : start + n].reshape(shape)


@dataclass(frozen=True)
class NoiseAugmenter:
    """Each training row gets one of ``levels`` (drawn uniformly) of the paper's noise.

    Called as it is, it draws fresh noise; :meth:`for_epoch` gives one that reads a pool.
    """

    layout: FeatureLayout
    modulus_range: tuple[float, float]
    levels: tuple[str, ...]
    pool: DrawPool | None = field(default=None, repr=False, compare=False)

    def __post_init__(self) -> None:
        unknown = [level for level in self.levels if level not in NOISE_LEVELS]
        if unknown or not self.levels:
            raise ValueError(f"noise levels must be some of {', '.join(NOISE_LEVELS)}: {unknown}")

    def for_epoch(self, rng: np.random.Generator, batch_shape: tuple[int, int]) -> NoiseAugmenter:
        """This augmenter reading one new pool, sized for batches of ``batch_shape`` (rows,
        features)."""
        rows, features = batch_shape
        size = POOL_BATCHES * 2 * math.prod(PolarNoise.draws_shape((rows, features)))
        return replace(self, pool=DrawPool.draw(size, rng))

    def __call__(self, x: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        fractions = np.array([noise_fraction(level) for level in self.levels], np.float32)
        row_fraction = fractions[rng.integers(0, len(self.levels), len(x))]
        noisy = np.flatnonzero(row_fraction > 0)
        if len(noisy) == len(x):  # one pass over the batch, whatever each row's level
            return self._perturb(x, row_fraction[:, None], rng)
        out = np.array(x, dtype=np.float32)
        if len(noisy):  # the rows of 'none' stay as they are
            out[noisy] = self._perturb(x[noisy], row_fraction[noisy, None], rng)
        return out

    def _perturb(self, x: np.ndarray, fraction: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        polar = x if self.layout == "polar" else convert_layout(x, self.layout, "polar")
        shape = (2, *PolarNoise.draws_shape(polar.shape))
        draws = standard_normal(shape, rng) if self.pool is None else self.pool.take(shape, rng)
        noisy = perturb_polar(polar, self.modulus_range, fraction, draws[0], draws[1])
        return noisy if self.layout == "polar" else convert_layout(noisy, "polar", self.layout)


def standard_normal(shape: tuple[int, ...], rng: np.random.Generator) -> np.ndarray:
    """float32 standard-normal draws from torch's generator, seeded from ``rng``."""
    generator = torch.Generator().manual_seed(int(rng.integers(2**63)))
    return torch.randn(shape, generator=generator).numpy()


def noisy_rows(prep: Prepared, rows: np.ndarray, level: str, seed: int = 0) -> np.ndarray:
    """Raw features of ``rows`` with the paper's noise at ``level`` (seeded, repeatable)."""
    noise = PolarNoise(modulus_range(prep.x, prep.layout, prep.split.train), level)
    return add_noise(prep.x[rows], prep.layout, noise, np.random.default_rng(seed))
