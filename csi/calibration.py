"""Calibrating the synthetic channel to a site from a survey: labelled real frames.

A network trained on the generator learns the generator's site: its seed-drawn per-element gain
and phase offsets, its common delay, its room. A survey (real frames at known positions, the
tidy CSV layout or a store) fixes what of that site the frames can identify:

- per-element complex gains (which carry the amplitude scale): closed-form least squares given
  the modelled propagation, up to one common phase that no frame can see;
- the common delay: closed-form from adjacent subcarriers, refined by a golden-section search
  on the fit;
- the user antenna's height and how much of the generator's room (its reflections and
  scatterers, scaled together) to keep: a small grid, chosen by the fit on held-out contiguous
  blocks of the survey, not on the frames fitted (a room term that only memorises the fitted
  frames makes the held-out blocks worse).

Every frame also gets its own common phase (the real receiver's phase differs from frame to
frame; the networks remove it in the graph), fitted with the gains by alternating least squares.
The result is a :class:`~csi.channel.ChannelParams` that ``hynn data synth --channel FILE``
takes, so a store of any density can be made for the site, and a report of the fit per element
and per subcarrier on the survey and by contiguous cross-validation within it.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from csi.channel import ChannelModel, ChannelParams, delay_phasor
from csi.features import from_features
from csi.geometry import N_SUBCARRIERS, SUBCARRIER_SPACING_HZ, ArrayName
from csi.store import CsiStore, StoreError
from csi.tidy import read_tidy_csv

CHANNEL_FORMAT = "hynn-site-channel"
CHANNEL_VERSION = 1
#: Candidate user antenna heights (m) and room scales (0: line of sight only).
HEIGHTS_M = (0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 1.0, 1.2)
ROOM_SCALES = (0.0, 0.25, 0.5, 1.0)
#: Common-delay search: a grid over this window (s) about the closed-form estimate, then
#: golden-section between the best point's neighbours.
DELAY_WINDOW_S = 4e-9
DELAY_GRID = 9
DELAY_TOL_S = 1e-11
ALS_ITERATIONS = 25
DEFAULT_FOLDS = 4


@dataclass(frozen=True)
class Survey:
    """Labelled frames of one site: complex CSI [N, A, 100] of elements ``antennas``."""

    csi: np.ndarray
    positions_mm: np.ndarray
    antennas: tuple[int, ...]
    array: ArrayName = "ULA"

    def __post_init__(self) -> None:
        n, a = len(self.positions_mm), len(self.antennas)
        if self.csi.shape != (n, a, N_SUBCARRIERS):
            raise ValueError(f"survey CSI {self.csi.shape} does not match {n} positions x {a}")
        if n < 2:
            raise ValueError("a survey needs at least two frames")

    @classmethod
    def read(cls, path: Path | str, array: ArrayName = "ULA") -> Survey:
        """A tidy CSV (the paper's layout: the paper's subset of its antenna count) or a store."""
        from csi.geometry import antenna_indices

        path = Path(path)
        if path.is_dir():
            store = CsiStore.open(path)
            return cls(
                np.asarray(store.csi, dtype=np.complex128),
                np.asarray(store.positions_mm, dtype=np.float64),
                tuple(store.antenna_indices),
                store.array,
            )
        features, positions = read_tidy_csv(path)
        h = from_features(features, "polar").astype(np.complex128)
        return cls(h, positions, antenna_indices(array, h.shape[1]), array)

    def rows(self, rows: np.ndarray | slice) -> Survey:
        return Survey(self.csi[rows], self.positions_mm[rows], self.antennas, self.array)


@dataclass(frozen=True)
class Calibration:
    """A fitted site: the generator's parameters and what the fit left over."""

    params: ChannelParams
    array: ArrayName
    #: Complex gain of each surveyed element, the scale included (the model's output units).
    gains: np.ndarray
    frame_phase_rad: np.ndarray
    report: dict[str, Any]

    def to_json(self) -> dict[str, Any]:
        return {
            "format": CHANNEL_FORMAT,
            "version": CHANNEL_VERSION,
            "array": self.array,
            "params": self.params.to_dict(),
            "fit": self.report,
        }

    def write(self, path: Path | str) -> None:
        path = Path(path)
        tmp = path.with_name(path.name + ".partial")
        tmp.write_text(json.dumps(self.to_json(), indent=2) + "\n")
        tmp.replace(path)


def read_channel(path: Path | str) -> tuple[ArrayName, ChannelParams]:
    """The array and parameters of a calibrated channel file (``hynn data calibrate``)."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise StoreError(f"cannot read the channel file {path}: {exc}") from None
    if not isinstance(doc, dict) or doc.get("format") != CHANNEL_FORMAT:
        raise StoreError(f"{path} is not a calibrated channel ({CHANNEL_FORMAT}) file")
    if doc.get("version") != CHANNEL_VERSION:
        raise StoreError(f"{path}: channel file version {doc.get('version')} is not supported")
    try:
        return doc["array"], ChannelParams.from_dict(doc["params"])
    except (KeyError, TypeError, ValueError) as exc:
        raise StoreError(f"{path}: bad channel parameters: {exc}") from None


def room_params(base: ChannelParams, room_scale: float, height_m: float) -> ChannelParams:
    """``base`` with its reflections and scatterers scaled by ``room_scale`` (0 drops them)."""
    if room_scale == 0.0:
        return replace(base, user_height_m=height_m, reflection_order=0, n_scatterers=0)
    return replace(
        base,
        user_height_m=height_m,
        reflection_side=base.reflection_side * room_scale,
        reflection_back=base.reflection_back * room_scale,
        reflection_front=base.reflection_front * room_scale,
        reflection_floor=base.reflection_floor * room_scale,
        reflection_ceiling=base.reflection_ceiling * room_scale,
        scatterer_amplitude=base.scatterer_amplitude * room_scale,
    )


def _als(
    h: np.ndarray, s: np.ndarray, iters: int = ALS_ITERATIONS
) -> tuple[np.ndarray, np.ndarray]:
    """Gains g [A] and unit frame phases c [N] minimising sum |h - c_n g_m s|^2.

    Each step is closed-form: g by least squares per element given c, then c as the phase of
    each frame's correlation with its model.
    """
    power = (np.abs(s) ** 2).sum(axis=(0, 2))
    c = np.ones(len(h), dtype=np.complex128)
    g = np.zeros(h.shape[1], dtype=np.complex128)
    for _ in range(iters):
        g = (np.conj(s) * h * np.conj(c)[:, None, None]).sum(axis=(0, 2)) / power
        c = _frame_phase(h, s * g[None, :, None])
    return g, c


def _frame_phase(h: np.ndarray, model: np.ndarray) -> np.ndarray:
    """Each frame's unit common phase that best aligns ``model`` with ``h``."""
    z = (np.conj(model) * h).sum(axis=(1, 2))
    return np.where(np.abs(z) > 0, z / np.maximum(np.abs(z), 1e-300), 1.0)


def _squared_residual(h: np.ndarray, model: np.ndarray) -> np.ndarray:
    """|h - c model|^2 [N, A, K] with each frame's common phase c fitted (held-out frames too:
    the phase is the receiver's, not the site's)."""
    return np.abs(h - _frame_phase(h, model)[:, None, None] * model) ** 2


def _nmse(h: np.ndarray, model: np.ndarray) -> float:
    return float(_squared_residual(h, model).sum() / (np.abs(h) ** 2).sum())


def _golden(f: Any, lo: float, hi: float, tol: float) -> float:
    ratio = (math.sqrt(5) - 1) / 2
    a, b = lo, hi
    c, d = b - ratio * (b - a), a + ratio * (b - a)
    fc, fd = f(c), f(d)
    while b - a > tol:
        if fc < fd:
            b, d, fd = d, c, fc
            c = b - ratio * (b - a)
            fc = f(c)
        else:
            a, c, fc = c, d, fd
            d = a + ratio * (b - a)
            fd = f(d)
    return (a + b) / 2


@dataclass
class _Fit:
    delay_s: float
    gains: np.ndarray
    frame_phase: np.ndarray
    nmse: float


def _fit_hardware(h: np.ndarray, r: np.ndarray) -> _Fit:
    """Common delay, gains and frame phases for the room's (tapered) response ``r``."""

    def cost(tau: float) -> float:
        s = r * delay_phasor(tau)
        g, c = _als(h, s, iters=8)
        return _nmse(h, s * g[None, :, None])

    # Adjacent subcarriers' products of h conj(r) lose the gains and the frame phases and keep
    # the delay's phase step: a closed-form start, refined on the fit itself.
    q = h * np.conj(r)
    step = np.angle((q[..., 1:] * np.conj(q[..., :-1])).sum())
    start = -step / (2 * np.pi * SUBCARRIER_SPACING_HZ)
    grid = start + np.linspace(-DELAY_WINDOW_S, DELAY_WINDOW_S, DELAY_GRID)
    best = int(np.argmin([cost(float(t)) for t in grid]))
    lo, hi = grid[max(best - 1, 0)], grid[min(best + 1, DELAY_GRID - 1)]
    delay_s = _golden(cost, float(lo), float(hi), DELAY_TOL_S)
    s = r * delay_phasor(delay_s)
    g, c = _als(h, s)
    return _Fit(delay_s, g, c, _nmse(h, s * g[None, :, None]))


def contiguous_folds(n: int, folds: int) -> list[np.ndarray]:
    """Row indices of ``folds`` contiguous blocks of ``n`` rows (the route's order)."""
    if not 2 <= folds <= n:
        raise ValueError(f"folds must be in 2..{n}, got {folds}")
    return [np.asarray(b) for b in np.array_split(np.arange(n), folds)]


def _room_response(survey: Survey, params: ChannelParams) -> np.ndarray:
    """The room's tapered response at the survey's positions and elements [N, A, 100]."""
    model = ChannelModel(survey.array, replace(params, common_delay_s=0.0))
    r = model.propagation(survey.positions_mm)[:, list(survey.antennas)].astype(np.complex128)
    return r * model.taper


def _cv_residual(survey: Survey, r: np.ndarray, folds: Sequence[np.ndarray]) -> np.ndarray:
    """Squared residual [N, A, K] of each held-out block under the fit on the other rows."""
    out = np.empty(survey.csi.shape)
    for block in folds:
        train = np.setdiff1d(np.arange(len(r)), block)
        fit = _fit_hardware(survey.csi[train], r[train])
        model = r[block] * delay_phasor(fit.delay_s) * fit.gains[None, :, None]
        out[block] = _squared_residual(survey.csi[block], model)
    return out


def _residual_report(h: np.ndarray, squared: np.ndarray) -> dict[str, Any]:
    """Normalised residual power (dB and share) overall, per element and per subcarrier."""
    power = np.abs(h) ** 2

    def db(x: np.ndarray) -> list[float]:
        return [round(10 * math.log10(max(float(v), 1e-30)), 2) for v in np.atleast_1d(x)]

    share = squared.sum() / power.sum()
    per_element = squared.sum(axis=(0, 2)) / power.sum(axis=(0, 2))
    per_subcarrier = squared.sum(axis=(0, 1)) / power.sum(axis=(0, 1))
    return {
        "nmse": float(share),
        "nmse_db": db(np.array(share))[0],
        "per_element_nmse_db": db(per_element),
        "per_subcarrier_nmse_db": db(per_subcarrier),
    }


def calibrate(
    survey: Survey,
    base: ChannelParams | None = None,
    *,
    heights_m: Sequence[float] = HEIGHTS_M,
    room_scales: Sequence[float] = ROOM_SCALES,
    folds: int = DEFAULT_FOLDS,
) -> Calibration:
    """Fit the generator's site parameters to ``survey`` (see the module docstring).

    ``base`` (default: the generator's defaults) gives everything the survey does not fit: the
    room's layout and seed, the element pattern, the noise. The room scale and height are
    chosen by the mean residual over ``folds`` contiguous held-out blocks.
    """
    base = base or ChannelParams()
    if max(survey.antennas) >= 64:
        raise ValueError(f"element indices {survey.antennas} are not of a 64-element array")
    blocks = contiguous_folds(len(survey.positions_mm), folds)
    power = float((np.abs(survey.csi) ** 2).sum())
    candidates = []
    for scale in room_scales:
        for height in heights_m:
            params = room_params(base, float(scale), float(height))
            r = _room_response(survey, params)
            cv = float(_cv_residual(survey, r, blocks).sum() / power)
            candidates.append({"room_scale": float(scale), "height_m": float(height), "cv": cv})
    best = min(candidates, key=lambda c: c["cv"])
    chosen = room_params(base, best["room_scale"], best["height_m"])
    r = _room_response(survey, chosen)
    fit = _fit_hardware(survey.csi, r)
    cv_squared = _cv_residual(survey, r, blocks)
    model = r * delay_phasor(fit.delay_s) * fit.gains[None, :, None]
    fitted_squared = _squared_residual(survey.csi, model)
    params = _with_gains(replace(chosen, common_delay_s=fit.delay_s), survey, fit.gains)
    gains_db = 20 * np.log10(np.abs(fit.gains))
    report = {
        "survey": {
            "frames": len(survey.positions_mm),
            "elements": list(survey.antennas),
            "array": survey.array,
        },
        "common_delay_ns": fit.delay_s * 1e9,
        "user_height_m": best["height_m"],
        "room_scale": best["room_scale"],
        "room_scale_given": len(set(room_scales)) == 1,
        "mean_modulus": params.mean_modulus,
        "element_gain_db": [round(float(v), 3) for v in gains_db],
        "element_phase_rad": [round(float(v), 4) for v in np.angle(fit.gains)],
        "fit": _residual_report(survey.csi, fitted_squared),
        "cross_validation": {"folds": folds, **_residual_report(survey.csi, cv_squared)},
        "candidates": candidates,
    }
    return Calibration(params, survey.array, fit.gains, np.angle(fit.frame_phase), report)


def _with_gains(params: ChannelParams, survey: Survey, gains: np.ndarray) -> ChannelParams:
    """``params`` whose surveyed elements have ``gains`` (which carry the scale) in the output.

    The elements keep gains about 0 dB (the median is taken out) and the mean modulus is set
    to what gives the output exactly the fitted gains: the unsurveyed elements keep their seed's.
    """
    level = float(np.median(np.abs(gains)))
    unit = gains / level
    element_gains = tuple(
        (int(e), float(20 * np.log10(abs(g))), float(np.angle(g)))
        for e, g in zip(survey.antennas, unit, strict=True)
    )
    with_gains = replace(params, element_gains=element_gains, mean_modulus=1.0)
    reference = 1.0 / ChannelModel(survey.array, with_gains).amplitude_scale
    return replace(with_gains, mean_modulus=level * reference)


def format_report(report: dict[str, Any]) -> str:
    """The fit report as text: the fitted site, then residuals per element and per subcarrier."""
    lines = [
        f"survey: {report['survey']['frames']} frames, {report['survey']['array']} elements "
        f"{report['survey']['elements']}",
        f"common delay {report['common_delay_ns']:.2f} ns, user height "
        f"{report['user_height_m']:.2f} m, room scale {report['room_scale']:g} ("
        + ("given" if report["room_scale_given"] else "chosen")
        + f"; the height chosen by {report['cross_validation']['folds']}-fold contiguous "
        f"cross-validation), mean modulus {report['mean_modulus']:.4f}",
        "element gains dB:  " + " ".join(f"{v:6.2f}" for v in report["element_gain_db"]),
        "element phases rad: " + " ".join(f"{v:6.2f}" for v in report["element_phase_rad"]),
        "",
        "normalised residual power, dB (0 dB: the model explains nothing of the frames)",
    ]
    for name, key in (("fitted on every frame", "fit"), ("held-out blocks", "cross_validation")):
        r = report[key]
        sub = np.asarray(r["per_subcarrier_nmse_db"])
        bands = [f"{float(np.mean(b)):.1f}" for b in np.array_split(sub, 10)]
        lines += [
            f"  {name}: {r['nmse_db']:.2f} dB ({100 * r['nmse']:.1f} % of the power)",
            "    per element:    " + " ".join(f"{v:6.2f}" for v in r["per_element_nmse_db"]),
            "    per 10 subcarriers: " + " ".join(bands),
        ]
    return "\n".join(lines)
