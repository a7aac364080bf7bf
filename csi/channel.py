"""A physically grounded synthetic channel in the KU Leuven dataset's frame, units and layout.

The real dataset (62 GB) cannot be fetched here, so frames are synthesised from geometry:
spherical-wave line of sight from the user antenna to every base-station element, image-method
reflections of a box room up to second order, a fixed cloud of point scatterers for the diffuse
part, a cos^q element pattern, fixed per-element gain and phase offsets (the real array is not
phase-calibrated), a common delay offset, a band-edge taper, AWGN and the dataset's 1/256
quantisation. The default parameters were fitted to the statistics of the real files (see
``hynn data stats``); they are facts of the model, not of the dataset.

The frequency response of P paths over K = 100 subcarriers is evaluated without K * P complex
exponentials per element: with K = 10 k1 + k0 it is a batch of (10 x P) @ (P x 10) products of
phasor powers, which is what keeps synthesising a store fast
(``benchmarks/bench_channel.py``, docs/decisions/014-synthetic-channel.md).
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from csi.blockage import Blocker, los_factor
from csi.geometry import (
    N_SUBCARRIERS,
    SPEED_OF_LIGHT_M_S,
    SUBCARRIER_SPACING_HZ,
    ArrayName,
    array_geometry,
    grid_positions_mm,
    subcarrier_frequencies_hz,
)

#: Rows of noise drawn from one seeded generator: output does not depend on the chunk size.
NOISE_BLOCK = 256


@dataclass(frozen=True)
class ChannelParams:
    """Parameters of the synthetic channel; the defaults reproduce the real files' statistics."""

    user_height_m: float = 0.5
    room_x_m: tuple[float, float] = (-3.5, 3.5)
    room_y_m: tuple[float, float] = (-0.6, 5.5)
    room_z_m: tuple[float, float] = (0.0, 3.0)
    #: Amplitude reflection coefficients: x walls, back (behind the array), front, floor, ceiling.
    reflection_side: float = -0.6
    reflection_back: float = -0.45
    reflection_front: float = -0.6
    reflection_floor: float = -0.75
    reflection_ceiling: float = -0.6
    reflection_order: int = 2
    n_scatterers: int = 60
    scatterer_amplitude: float = 0.15
    scatterer_x_m: tuple[float, float] = (-8.0, 8.0)
    scatterer_y_m: tuple[float, float] = (0.5, 6.0)
    scatterer_z_m: tuple[float, float] = (0.0, 3.0)
    #: Element amplitude pattern cos^q of the angle from broadside, floored at ``back_gain``.
    pattern_exponent: float = 4.5
    back_gain: float = 0.1
    gain_offset_std_db: float = 1.4
    common_delay_s: float = -13.4e-9
    taper_depth: float = 0.3
    taper_width: float = 3.0
    #: Mean modulus over the four squares, as in the real data.
    mean_modulus: float = 0.5
    snr_db: float | None = 25.0
    quantise: bool = True
    #: Seed of the environment (scatterers, element offsets): the "room", fixed across runs.
    environment_seed: int = 2021
    #: Measured per-element gains, (element, gain dB, phase rad) each, replacing those elements'
    #: seed-drawn offsets: a site's calibration (csi.calibration). Empty: all drawn from the seed.
    element_gains: tuple[tuple[int, float, float], ...] = ()
    #: Blockers standing in the room for good (a cabinet), (x m, y m, width m, height m) each
    #: (:class:`csi.blockage.Blocker`): they block the line of sight of whoever is behind them.
    blockers: tuple[tuple[float, float, float, float], ...] = ()

    def __post_init__(self) -> None:
        for entry in self.element_gains:
            if len(entry) != 3 or not 0 <= int(entry[0]) < 64:
                raise ValueError(f"element gain {entry!r} is not (element 0..63, dB, rad)")
        for blocker in self.blockers:
            if len(blocker) != 4:
                raise ValueError(f"blocker {blocker!r} is not (x m, y m, width m, height m)")
            Blocker(*blocker)

    def to_dict(self) -> dict[str, object]:
        """JSON-ready fields; ``element_gains`` and ``blockers`` only when set, so a store made
        without them has the manifest it would have had without the fields."""
        values = dict(vars(self))
        for optional in ("element_gains", "blockers"):
            if not values[optional]:
                del values[optional]
        return values

    @classmethod
    def from_dict(cls, values: dict[str, object]) -> ChannelParams:
        """Inverse of :meth:`to_dict` (JSON turns tuples into lists)."""
        return cls(**{k: _tuples(v) for k, v in values.items()})  # type: ignore[arg-type]


def _tuples(value: object) -> object:
    """Lists (JSON's arrays) back into the tuples the frozen parameters hold, nested too."""
    return tuple(_tuples(v) for v in value) if isinstance(value, list) else value


@dataclass
class ChannelModel:
    """Noise-free and noisy CSI at arbitrary user positions for one array configuration.

    >>> model = ChannelModel()                      # ULA, default parameters
    >>> h = model.csi(np.array([[-800.0, 3400.0]]))  # complex64 [1, 64, 100]
    """

    array: ArrayName = "ULA"
    params: ChannelParams = field(default_factory=ChannelParams)

    def __post_init__(self) -> None:
        p = self.params
        geometry = array_geometry(self.array)
        self._antennas_m = geometry.positions_mm / 1000.0
        self._normals = geometry.normals
        env = np.random.default_rng(p.environment_seed)
        lo = np.array([p.scatterer_x_m[0], p.scatterer_y_m[0], p.scatterer_z_m[0]])
        hi = np.array([p.scatterer_x_m[1], p.scatterer_y_m[1], p.scatterer_z_m[1]])
        self._scatterers_m = lo + (hi - lo) * env.random((p.n_scatterers, 3))
        g = env.normal(size=p.n_scatterers) + 1j * env.normal(size=p.n_scatterers)
        self._scatterer_gain = p.scatterer_amplitude * g / np.sqrt(2)
        self._element_gain = 10 ** (env.normal(0.0, p.gain_offset_std_db, 64) / 20) * np.exp(
            2j * np.pi * env.random(64)
        )
        for element, gain_db, phase_rad in p.element_gains:
            self._element_gain[int(element)] = 10 ** (gain_db / 20) * np.exp(1j * phase_rad)
        self._images = _image_operators(p)
        k = np.arange(N_SUBCARRIERS)
        taper = (1 - p.taper_depth * np.exp(-k / p.taper_width)) * (
            1 - p.taper_depth * np.exp(-(N_SUBCARRIERS - 1 - k) / p.taper_width)
        )
        self._per_subcarrier = taper * delay_phasor(p.common_delay_s)  # [100]
        # Scatterer -> element legs are fixed: precompute their length and element gain.
        leg = self._antennas_m[:, None, :] - self._scatterers_m[None, :, :]  # [64, S, 3]
        self._leg_m = np.linalg.norm(leg, axis=-1)
        self._leg_pattern = self._pattern(-leg / self._leg_m[..., None])

    def _pattern(self, direction: np.ndarray) -> np.ndarray:
        """Element amplitude gain for unit directions [..., 64, P, 3] (element -> source)."""
        cos = np.sum(direction * self._normals[:, None, :], axis=-1)
        q = self.params.pattern_exponent
        return np.maximum(np.clip(cos, 0.0, 1.0) ** q, self.params.back_gain)

    @cached_property
    def blockers(self) -> tuple[Blocker, ...]:  # the site's own (ChannelParams.blockers)
        return tuple(Blocker(*b) for b in self.params.blockers)

    def _paths(
        self, users_m: np.ndarray, blockers: Sequence[Blocker] = ()
    ) -> tuple[np.ndarray, np.ndarray]:
        """Complex amplitudes and delays (s) of every path: [N, 64, P] each; ``blockers`` block
        the line of sight (path 0)."""
        scale, offset, coef = self._images  # images: u' = u * scale + offset
        sources = users_m[:, None, :] * scale[None] + offset[None]  # [N, I, 3]
        vec = sources[:, None, :, :] - self._antennas_m[None, :, None, :]  # [N, 64, I, 3]
        dist = np.linalg.norm(vec, axis=-1)
        amp_img = coef[None, None, :] * self._pattern(vec / dist[..., None]) / dist
        d_user = np.linalg.norm(users_m[:, None, :] - self._scatterers_m[None], axis=-1)  # [N, S]
        dist_sc = d_user[:, None, :] + self._leg_m[None]  # [N, 64, S]
        amp_sc = self._scatterer_gain[None, None, :] * self._leg_pattern[None] / dist_sc
        amp = np.concatenate([amp_img.astype(np.complex128), amp_sc], axis=-1)
        if blockers:
            amp[..., 0] *= los_factor(users_m, self._antennas_m, blockers)
        delay = np.concatenate([dist, dist_sc], axis=-1) / SPEED_OF_LIGHT_M_S
        return amp, delay

    def _response(self, users_m: np.ndarray, blockers: Sequence[Blocker] = ()) -> np.ndarray:
        """Noise-free, unscaled frequency response [N, 64, 100] (complex64)."""
        h = self._propagation(users_m, blockers)
        h *= (self._element_gain[None, :, None] * self._per_subcarrier[None, None, :]).astype(
            np.complex64
        )
        return h

    @property
    def taper(self) -> np.ndarray:
        """The band-edge taper [100] (real) of every element."""
        return np.abs(self._per_subcarrier)

    def propagation(self, positions_mm: np.ndarray) -> np.ndarray:
        """The room's response [N, 64, 100] at (x, y[, z]) mm before the element gains, the
        taper, the common delay and the scale: what a site calibration fits those to."""
        users = self._users_m(positions_mm)
        return np.concatenate(
            [self._propagation(users[i : i + 64], self.blockers) for i in range(0, len(users), 64)]
        )

    def _propagation(self, users_m: np.ndarray, blockers: Sequence[Blocker] = ()) -> np.ndarray:
        """The paths' sum [N, 64, 100] (complex64), before the element and subcarrier factors."""
        amp, delay = self._paths(users_m, blockers)
        f0 = subcarrier_frequencies_hz()[0]
        # Carrier phase in float64 (hundreds of cycles), reduced to one cycle before float32.
        carrier = (2 * np.pi * np.mod(f0 * delay, 1.0)).astype(np.float32)
        slope = (2 * np.pi * SUBCARRIER_SPACING_HZ * delay).astype(np.float32)
        k = np.arange(10, dtype=np.float32)
        e0 = _unit_phasors(carrier[..., None] + slope[..., None] * k)  # [N, 64, P, k0]
        e0 *= amp.astype(np.complex64)[..., None]
        e1 = _unit_phasors(slope[..., None, :] * (10 * k)[:, None])  # [N, 64, k1, P]
        n, m = amp.shape[:2]
        return np.matmul(e1, e0).reshape(n, m, N_SUBCARRIERS)  # [N, 64, k1 * 10 + k0]

    @cached_property
    def _reference_modulus(self) -> np.ndarray:
        """Unscaled noise-free modulus over a 100 mm grid of the four squares (no blocker: the
        scale is the room's, and a blocker takes power away from it)."""
        users = self._users_m(grid_positions_mm(100.0))
        return np.abs(
            np.concatenate([self._response(users[i : i + 64]) for i in range(0, len(users), 64)])
        )

    @property
    def amplitude_scale(self) -> float:
        """Scale that gives the configured mean modulus over the four squares."""
        return float(self.params.mean_modulus / self._reference_modulus.mean())

    @property
    def noise_std(self) -> float:
        """Per-component AWGN standard deviation for the configured SNR (0 when disabled)."""
        if self.params.snr_db is None:
            return 0.0
        power = float(np.mean((self._reference_modulus * self.amplitude_scale) ** 2))
        return float(np.sqrt(power / 10 ** (self.params.snr_db / 10) / 2))

    def _users_m(self, positions_mm: np.ndarray) -> np.ndarray:
        pos = np.asarray(positions_mm, dtype=np.float64)
        if pos.ndim != 2 or pos.shape[1] not in (2, 3):
            raise ValueError(f"positions must be [N, 2] or [N, 3] in mm, got {pos.shape}")
        if not np.isfinite(pos).all():
            raise ValueError("positions contain NaN or Inf")
        users = np.empty((len(pos), 3))
        users[:, :2] = pos[:, :2] / 1000.0
        users[:, 2] = pos[:, 2] / 1000.0 if pos.shape[1] == 3 else self.params.user_height_m
        return users

    def csi(
        self,
        positions_mm: np.ndarray,
        rng: np.random.Generator | None = None,
        blockers: Sequence[Blocker] = (),
    ) -> np.ndarray:
        """CSI [N, 64, 100] complex64 at (x, y[, z]) positions in mm.

        With ``rng`` the frame carries the measurement's AWGN and quantisation; without it, the
        noise-free (and unquantised) channel. ``blockers`` stand in the room for these frames
        (a person walking by) beside the site's own.
        """
        users = self._users_m(positions_mm)
        blockers = (*self.blockers, *blockers)
        out = np.empty((len(users), 64, N_SUBCARRIERS), dtype=np.complex64)
        step = 64  # rows per evaluation: bounds the [rows, 64, P, 10] phasor tables
        for start in range(0, len(users), step):
            out[start : start + step] = self._response(users[start : start + step], blockers)
        out *= np.float32(self.amplitude_scale)
        if rng is not None:
            self._measure(out, rng)
        return out

    def _measure(self, h: np.ndarray, rng: np.random.Generator) -> None:
        """Add AWGN and quantise, in place."""
        if self.noise_std > 0:
            noise = rng.normal(0.0, self.noise_std, (*h.shape, 2)).astype(np.float32)
            h += noise[..., 0] + 1j * noise[..., 1]
        if self.params.quantise:
            h.real = np.round(h.real * 256) / 256
            h.imag = np.round(h.imag * 256) / 256


def delay_phasor(delay_s: float) -> np.ndarray:
    """Each subcarrier's phase factor [100] of a common delay (about the band's centre)."""
    k = np.arange(N_SUBCARRIERS)
    return np.exp(-2j * np.pi * (k - (N_SUBCARRIERS - 1) / 2) * SUBCARRIER_SPACING_HZ * delay_s)


def _unit_phasors(phase: np.ndarray) -> np.ndarray:
    """exp(-j phase) as complex64, through float32 cos/sin (much faster than complex exp)."""
    pairs = np.empty((*phase.shape, 2), dtype=np.float32)
    np.cos(phase, out=pairs[..., 0])
    np.sin(phase, out=pairs[..., 1])
    np.negative(pairs[..., 1], out=pairs[..., 1])
    return pairs.view(np.complex64)[..., 0]


def _image_operators(p: ChannelParams) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Image sources of a box room as affine maps u -> u * scale + offset, with coefficients.

    Index 0 is the line of sight. Reflections off perpendicular walls commute, so a second-order
    image is kept once per unordered pair; off two parallel walls, once per order.
    """
    walls = [  # (axis, plane coordinate, coefficient)
        (0, p.room_x_m[0], p.reflection_side),
        (0, p.room_x_m[1], p.reflection_side),
        (1, p.room_y_m[0], p.reflection_back),
        (1, p.room_y_m[1], p.reflection_front),
        (2, p.room_z_m[0], p.reflection_floor),
        (2, p.room_z_m[1], p.reflection_ceiling),
    ]

    def reflect(
        scale: np.ndarray, offset: np.ndarray, wall: tuple[int, float, float]
    ) -> tuple[np.ndarray, np.ndarray]:
        axis, plane, _ = wall
        scale, offset = scale.copy(), offset.copy()
        scale[axis] = -scale[axis]
        offset[axis] = 2 * plane - offset[axis]
        return scale, offset

    ops = [(np.ones(3), np.zeros(3), 1.0)]
    if p.reflection_order >= 1:
        for w in walls:
            s, o = reflect(np.ones(3), np.zeros(3), w)
            ops.append((s, o, w[2]))
    if p.reflection_order >= 2:
        for i, j in itertools.permutations(range(6), 2):
            if walls[i][0] != walls[j][0] and i > j:
                continue  # perpendicular walls: (i, j) and (j, i) give the same image
            s, o = reflect(*reflect(np.ones(3), np.zeros(3), walls[i]), wall=walls[j])
            ops.append((s, o, walls[i][2] * walls[j][2]))
    if p.reflection_order > 2:
        raise ValueError("reflection_order above 2 is not supported")
    scale = np.array([op[0] for op in ops])
    offset = np.array([op[1] for op in ops])
    coef = np.array([op[2] for op in ops])
    return scale, offset, coef
