"""CSI frames -> the flat float32 feature vectors the models read, in the paper's column order.

A frame is complex [A, 100] (antennas x subcarriers). Features are antenna-major, then
subcarrier, then the pair (modulus, argument) for the ``polar`` layout or (real, imaginary) for
the ``cartesian`` one: exactly the columns ``A1S1Mod, A1S1Arg, A1S2Mod, ...`` of the paper's
tidy tables. Arguments are in radians, in (-pi, pi].
"""

from __future__ import annotations

from typing import Literal

import numpy as np

from csi.geometry import N_SUBCARRIERS

FeatureLayout = Literal["polar", "cartesian"]
FEATURE_LAYOUTS: tuple[FeatureLayout, ...] = ("polar", "cartesian")
_SUFFIXES: dict[str, tuple[str, str]] = {"polar": ("Mod", "Arg"), "cartesian": ("Re", "Im")}


def _check_layout(layout: str) -> None:
    if layout not in _SUFFIXES:
        raise ValueError(f"unknown feature layout {layout!r}; expected 'polar' or 'cartesian'")


def n_features(n_antennas: int) -> int:
    """Length of the feature vector of an ``n_antennas`` frame (two values per cell)."""
    return 2 * n_antennas * N_SUBCARRIERS


def feature_names(n_antennas: int, layout: FeatureLayout = "polar") -> list[str]:
    """Column names in feature order: ``A1S1Mod, A1S1Arg, ...`` (antennas numbered from 1)."""
    _check_layout(layout)
    a, b = _SUFFIXES[layout]
    return [
        f"A{i}S{s}{kind}"
        for i in range(1, n_antennas + 1)
        for s in range(1, N_SUBCARRIERS + 1)
        for kind in (a, b)
    ]


def to_features(csi: np.ndarray, layout: FeatureLayout = "polar") -> np.ndarray:
    """Complex CSI [..., A, 100] -> float32 features [..., A * 100 * 2]."""
    _check_layout(layout)
    h = np.asarray(csi)
    if h.ndim < 2 or h.shape[-1] != N_SUBCARRIERS:
        raise ValueError(f"CSI must have shape [..., antennas, {N_SUBCARRIERS}], got {h.shape}")
    out = np.empty((*h.shape, 2), dtype=np.float32)
    if layout == "polar":
        out[..., 0] = np.abs(h)
        out[..., 1] = np.angle(h)
    else:
        out[..., 0] = h.real
        out[..., 1] = h.imag
    flat = out.reshape(*h.shape[:-2], -1)
    return canonical_polar(flat) if layout == "polar" else flat


def canonical_polar(features: np.ndarray) -> np.ndarray:
    """Arguments in (-pi, pi], in place: one feature value per phase, whoever computed it.

    ``np.angle`` gives -pi for a negative real part with imaginary -0.0 (frequent after the
    1/256 quantisation) and +pi with +0.0; a model must see the same phase as the same value.
    """
    arguments = features[..., 1::2]
    arguments[arguments <= np.float32(-np.pi)] = np.float32(np.pi)
    return features


def from_features(features: np.ndarray, layout: FeatureLayout = "polar") -> np.ndarray:
    """Inverse of :func:`to_features`: float features [..., A * 200] -> complex64 [..., A, 100]."""
    _check_layout(layout)
    x = np.asarray(features, dtype=np.float64)
    if x.shape[-1] % (2 * N_SUBCARRIERS):
        raise ValueError(
            f"feature vectors must have a multiple of {2 * N_SUBCARRIERS} values, got {x.shape[-1]}"
        )
    pairs = x.reshape(*x.shape[:-1], -1, N_SUBCARRIERS, 2)
    if layout == "polar":
        # float32(pi) > pi: clip first, so an argument of +-pi keeps its sign through the sine.
        h = pairs[..., 0] * np.exp(1j * np.clip(pairs[..., 1], -np.pi, np.pi))
    else:
        h = pairs[..., 0] + 1j * pairs[..., 1]
    return h.astype(np.complex64)


def convert_layout(
    features: np.ndarray, source: FeatureLayout, target: FeatureLayout
) -> np.ndarray:
    """Re-express feature vectors in another layout (identity when they already match)."""
    if source == target:
        _check_layout(source)
        same = np.array(features, dtype=np.float32)
        return canonical_polar(same) if source == "polar" else same
    return to_features(from_features(features, source), target)
