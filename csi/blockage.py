"""Blocked line of sight: a person or a cabinet between the robot and the array.

The dataset has no non-line-of-sight room here, so blockage is modelled, with these
assumptions stated:

- A blocker is a thin absorbing rectangular screen standing on the floor (a person: 0.4 m wide,
  1.8 m tall; a cabinet: wider), centred at its (x, y) and turned to face each ray, as a round
  body would. Nothing passes through it (a human body attenuates 2.6 GHz by well over 20 dB),
  nor under it: the field diffracts round its sides and over its top.
- Only the line of sight is blocked. The room's reflections and the scatterers arrive by other
  routes and are kept as they are, which underestimates what a blocker next to the robot takes.
- The field behind the screen is the Fresnel-Kirchhoff diffraction of a rectangle (Babinet:
  one minus what the rectangle's aperture would pass), paraxial, evaluated at the carrier: the
  20 MHz band changes the Fresnel parameter by under 0.4 %, so the factor is taken as flat over
  the subcarriers. A screen edge on the ray gives the knife-edge's half field (-6 dB).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from csi.geometry import CENTRE_FREQUENCY_HZ, SPEED_OF_LIGHT_M_S

CARRIER_WAVELENGTH_M = SPEED_OF_LIGHT_M_S / CENTRE_FREQUENCY_HZ


@dataclass(frozen=True)
class Blocker:
    """A vertical absorbing screen on the floor at (``x_m``, ``y_m``), facing each ray."""

    x_m: float
    y_m: float
    width_m: float = 0.4
    height_m: float = 1.8

    def __post_init__(self) -> None:
        if not (self.width_m > 0 and self.height_m > 0):
            raise ValueError(f"a blocker needs a positive width and height, got {self}")


def fresnel(x: np.ndarray) -> np.ndarray:
    """``C(x) - j S(x)``, the Fresnel integral of ``exp(-j pi t^2 / 2)`` from 0 to ``x``, by
    the rational approximations of Abramowitz and Stegun 7.3.32-33 (error below 2e-3)."""
    x = np.asarray(x, dtype=np.float64)
    a = np.abs(x)
    f = (1 + 0.926 * a) / (2 + 1.792 * a + 3.104 * a**2)
    g = 1 / (2 + 4.142 * a + 3.492 * a**2 + 6.670 * a**3)
    phase = np.pi * a**2 / 2
    c = 0.5 + f * np.sin(phase) - g * np.cos(phase)
    s = 0.5 - f * np.cos(phase) - g * np.sin(phase)
    return np.sign(x) * (c - 1j * s)


def los_factor(
    users_m: np.ndarray,
    antennas_m: np.ndarray,
    blockers: Sequence[Blocker],
    wavelength_m: float = CARRIER_WAVELENGTH_M,
) -> np.ndarray:
    """The complex factor [N, A] of each user-to-element line of sight: 1 unblocked, about 0
    behind a wide screen, 0.5 with a screen's edge on the ray."""
    factor = np.ones((len(users_m), len(antennas_m)), dtype=np.complex128)
    for b in blockers:
        factor *= _screen(users_m, antennas_m, b, wavelength_m)
    return factor


def _screen(
    users_m: np.ndarray, antennas_m: np.ndarray, b: Blocker, wavelength_m: float
) -> np.ndarray:
    """One screen's factor [N, A] (1 where it does not stand between the two ends)."""
    ray = antennas_m[None, :, :] - users_m[:, None, :]  # [N, A, 3]
    horizontal = np.linalg.norm(ray[..., :2], axis=-1)
    along = ray[..., :2] / horizontal[..., None]  # the ray's horizontal direction
    to_centre = np.array([b.x_m, b.y_m])[None, None, :] - users_m[:, None, :2]
    d1_h = np.sum(to_centre * along, axis=-1)  # horizontal distance to the screen's plane
    inside = (d1_h > 0) & (d1_h < horizontal)
    share = np.clip(d1_h / horizontal, 0.0, 1.0)
    length = np.linalg.norm(ray, axis=-1)
    d1 = np.maximum(share * length, 1e-6)
    d2 = np.maximum((1 - share) * length, 1e-6)
    k = np.sqrt(2 * (d1 + d2) / (wavelength_m * d1 * d2))  # Fresnel units per metre
    # the screen's centre to one side of the ray (across it), and the ray's height there
    across = along[..., 1] * to_centre[..., 0] - along[..., 0] * to_centre[..., 1]
    z = users_m[:, None, 2] + share * ray[..., 2]
    u = [(across - b.width_m / 2) * k, (across + b.width_m / 2) * k]
    top = (b.height_m - z) * k
    below = 0.5 - 0.5j  # the screen reaches down to the floor: from minus infinity in v
    passed = 0.5j * (fresnel(u[1]) - fresnel(u[0])) * (fresnel(top) + below)
    return np.where(inside, 1.0 - passed, 1.0)


#: How a store's people stand (:func:`people_in_the_way`): each on the line from its position to
#: one of the array's elements, drawn at random, at a share of the way drawn from ``ALONG``,
#: sidestepped by up to ``SIDESTEP_M`` (so that some hide only part of the array), their width
#: and height drawn from ``WIDTH_M`` and ``HEIGHT_M``.
ALONG = (0.1, 0.9)
SIDESTEP_M = 0.3
WIDTH_M = (0.35, 0.6)
HEIGHT_M = (1.5, 1.9)


def people_in_the_way(positions_m: np.ndarray, antennas_m: np.ndarray, seed: int) -> np.ndarray:
    """[N, 4] ``(x, y, width, height)`` m of a person standing between each of the positions
    [N, 2] and the array (elements ``antennas_m`` [A, 3]), drawn from ``seed``: the same
    positions and seed give the same people, so a store's manifest says who stood where."""
    xy = np.asarray(positions_m, dtype=np.float64)[:, :2]
    rng = np.random.default_rng([seed, 0xB10C])
    n = len(xy)
    element = rng.integers(0, len(antennas_m), n)
    along, sidestep = rng.uniform(*ALONG, n), rng.uniform(-SIDESTEP_M, SIDESTEP_M, n)
    width, height = rng.uniform(*WIDTH_M, n), rng.uniform(*HEIGHT_M, n)
    to_array = np.asarray(antennas_m, dtype=np.float64)[element, :2] - xy
    unit = to_array / np.linalg.norm(to_array, axis=1, keepdims=True)
    across = np.stack([-unit[:, 1], unit[:, 0]], axis=1)
    centre = xy + along[:, None] * to_array + sidestep[:, None] * across
    return np.column_stack([centre, width, height])


def blockers_of(row: np.ndarray) -> tuple[Blocker, ...]:
    """The blockers of one row of :func:`people_in_the_way` (none for a NaN row)."""
    return () if np.isnan(row[0]) else (Blocker(*(float(v) for v in row)),)
