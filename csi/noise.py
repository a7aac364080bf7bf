"""The paper's measurement-noise model for simulated robot frames.

Gaussian noise whose standard deviation is a percentage of each feature kind's range -- the
modulus range seen in the training data, and 2 pi for the argument -- added to polar features
and clipped back into the valid range. Levels none / low / medium / high are 0 / 10 / 20 / 30 %.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from csi.features import canonical_polar
from csi.paper import NOISE_LEVELS


def noise_fraction(level: str | float) -> float:
    """A level name (``none``, ``low``, ...) or a fraction in [0, 1] -> the fraction."""
    if isinstance(level, str):
        try:
            return NOISE_LEVELS[level]
        except KeyError:
            raise ValueError(
                f"unknown noise level {level!r}; expected one of {', '.join(NOISE_LEVELS)}"
            ) from None
    fraction = float(level)
    if not 0.0 <= fraction <= 1.0:
        raise ValueError(f"noise fraction must be in [0, 1], got {fraction}")
    return fraction


@dataclass(frozen=True)
class PolarNoise:
    """Adds the paper's noise to polar feature vectors (``A1S1Mod, A1S1Arg, ...`` order).

    ``modulus_range`` is (min, max) of the modulus over the training data (see
    :meth:`fit`); noisy moduli are clipped to it, noisy arguments to [-pi, pi].
    """

    modulus_range: tuple[float, float]
    level: str | float = "none"

    @classmethod
    def fit(cls, polar_features: np.ndarray, level: str | float = "none") -> PolarNoise:
        """Take the modulus range from training features."""
        modulus = np.asarray(polar_features)[..., 0::2]
        return cls((float(modulus.min()), float(modulus.max())), level)

    def __call__(self, polar_features: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Noisy copies of the features, the draws taken from ``rng``."""
        if noise_fraction(self.level) == 0.0:
            return np.array(polar_features, dtype=np.float32, copy=True)
        shape = self.draws_shape(np.shape(polar_features))
        return self.perturb(polar_features, rng.standard_normal(shape), rng.standard_normal(shape))

    @staticmethod
    def draws_shape(features_shape: tuple[int, ...]) -> tuple[int, ...]:
        """The shape of each of :meth:`perturb`'s two draws: one per modulus (or argument)."""
        return (*features_shape[:-1], (features_shape[-1] + 1) // 2)

    def perturb(
        self, polar_features: np.ndarray, modulus_draws: np.ndarray, argument_draws: np.ndarray
    ) -> np.ndarray:
        """Noisy copies of the features from given standard-normal draws (one per modulus, one
        per argument), so that a caller with a faster generator (training's) brings its own."""
        fraction = noise_fraction(self.level)
        return perturb_polar(
            polar_features, self.modulus_range, fraction, modulus_draws, argument_draws
        )


def perturb_polar(
    polar_features: np.ndarray,
    modulus_range: tuple[float, float],
    fraction: float | np.ndarray,
    modulus_draws: np.ndarray,
    argument_draws: np.ndarray,
) -> np.ndarray:
    """The paper's noise at ``fraction`` of each range from given draws (a new float32 array,
    arguments in (-pi, pi] as :func:`csi.features.canonical_polar` gives them).

    ``fraction`` may be one per row (shape [N, 1]) so a batch of mixed levels costs one pass.
    """
    x = np.array(polar_features, dtype=np.float32, copy=True)
    if np.all(np.asarray(fraction) == 0.0):
        return x
    lo, hi = modulus_range
    f = np.asarray(fraction, dtype=np.float32)
    modulus, argument = x[..., 0::2], x[..., 1::2]
    modulus += (f * np.float32(hi - lo)) * modulus_draws.astype(np.float32, copy=False)
    argument += (f * np.float32(2 * np.pi)) * argument_draws.astype(np.float32, copy=False)
    np.clip(modulus, lo, hi, out=modulus)
    np.clip(argument, -np.pi, np.pi, out=argument)
    return canonical_polar(x)
