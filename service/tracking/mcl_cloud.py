"""The ``mcl`` mode's particle cloud as numbers: its stored form and back, the generator's state,
the area as a mask, the weighted moments and the low-variance resampling.

A particle is a row ``[x, y, heading, speed, wheel scale]`` (:data:`X` .. :data:`S`): the
unicycle's pose, its speed along the heading (the velocity ``speed (cos h, sin h)`` of a
constant-velocity track without odometry) and the robot's wheel scale. The arrays are
column-major (each column contiguous: the filter works column by column) and stored so, as
``[5, N]`` float32.
"""

from __future__ import annotations

import base64
import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from service.tracking import motion
from service.tracking.area import Area
from service.tracking.state import ParticleState

X, Y, H, V, S = range(5)
COLUMNS = 5


@dataclass
class Cloud:
    """A cloud being worked on: float64 particles, normalised weights, the live generator and
    the rest of :class:`~service.tracking.state.ParticleState`."""

    p: np.ndarray  # [N, COLUMNS], column-major
    w: np.ndarray  # [N]
    rng: np.random.Generator
    short: float = 0.0
    long: float = 0.0
    twist: list[float] | None = None
    injected: int = 0
    #: The weights are all alike (just resampled): stored as nothing.
    uniform: bool = False

    def stored(self) -> ParticleState:
        return ParticleState(
            particles=_encode(self.p.T),
            weights="" if self.uniform else _encode(self.w),
            rng=rng_text(self.rng),
            short=self.short,
            long=self.long,
            twist=self.twist,
            injected=self.injected,
        )


def load(state: ParticleState) -> Cloud:
    p = _decode(state.particles).reshape(COLUMNS, -1).T
    uniform = not state.weights
    w = np.full(len(p), 1.0 / len(p)) if uniform else _decode(state.weights)
    return Cloud(
        p,
        w / w.sum(),
        generator(state.rng),
        state.short,
        state.long,
        state.twist,
        state.injected,
        uniform,
    )


def _encode(a: np.ndarray) -> str:
    return base64.b64encode(np.ascontiguousarray(a, dtype=np.float32).tobytes()).decode("ascii")


def _decode(text: str) -> np.ndarray:
    return np.frombuffer(base64.b64decode(text), dtype=np.float32).astype(np.float64)


@lru_cache(maxsize=16)
def _seeds(seed: int) -> np.random.SeedSequence:
    """The seed's sequence, made once: a bit generator costs less made from it than from the
    seed (and a stored state replaces what it seeds anyway)."""
    return np.random.SeedSequence(seed)


def rng_text(rng: np.random.Generator) -> str:
    """PCG64's state as text (its 128-bit integers in hex: JSON numbers would not hold them)."""
    st = rng.bit_generator.state
    inner = st["state"]
    return f"{inner['state']:x}:{inner['inc']:x}:{st['has_uint32']}:{st['uinteger']}"


def generator(text: str, seed: int = 0) -> np.random.Generator:
    """The generator a stored state names, or a fresh one at ``seed`` when there is none."""
    bits = np.random.PCG64(_seeds(seed))
    if text:
        state, inc, has, value = text.split(":")
        bits.state = {
            "bit_generator": "PCG64",
            "state": {"state": int(state, 16), "inc": int(inc, 16)},
            "has_uint32": int(has),
            "uinteger": int(value),
        }
    return np.random.Generator(bits)


def gaussian(
    rng: np.random.Generator, mean: tuple[float, float], R: motion.Sym2, n: int
) -> np.ndarray:
    """``n`` points [n, 2] drawn from N(mean, R)."""
    a, b, c = R
    l00 = math.sqrt(max(a, 1e-12))
    l10 = b / l00
    l11 = math.sqrt(max(c - l10 * l10, 1e-12))
    e = rng.standard_normal((n, 2))
    return np.stack([mean[0] + l00 * e[:, 0], mean[1] + l10 * e[:, 0] + l11 * e[:, 1]], axis=1)


def inside(area: Area, xy: np.ndarray) -> np.ndarray:
    """Which points [N, 2] lie inside the polygon or on its boundary (as
    :meth:`~service.tracking.area.Area.contains`, vectorised: the even-odd rule, then the
    distance to the edges of the points it leaves out)."""
    v = np.asarray(area.vertices, dtype=float)
    a = np.roll(v, 1, axis=0)  # edge i runs from vertex i - 1 to vertex i
    d = v - a
    y = xy[:, 1:2]
    spans = (a[:, 1] > y) != (v[:, 1] > y)
    with np.errstate(divide="ignore", invalid="ignore"):
        cross = a[:, 0] + (y - a[:, 1]) * d[:, 0] / d[:, 1]
        inv = 1.0 / np.einsum("ij,ij->i", d, d)
    crossings = (spans & (xy[:, 0:1] < cross)).sum(axis=1)
    found: np.ndarray = crossings % 2 == 1
    out = np.flatnonzero(~found)
    if len(out):
        q = xy[out, None, :] - a  # [M, E, 2]
        u = np.clip(np.nan_to_num(np.einsum("mej,ej->me", q, d) * inv), 0.0, 1.0)
        gap = q - u[..., None] * d
        found[out] = np.einsum("mej,mej->me", gap, gap).min(axis=1) < 1e-12
    return found


def into(area: Area, draw: np.ndarray, redraw: np.ndarray) -> None:
    """Points [N, 2] of ``draw`` outside the area replaced in place by the ``redraw`` points at
    the same rows (another draw from the same law), then any still outside projected in."""
    out = ~inside(area, draw)
    draw[out] = redraw[out]
    for i in np.flatnonzero(~inside(area, draw)):
        draw[i] = area.project(float(draw[i, 0]), float(draw[i, 1]))


def velocity(p: np.ndarray) -> np.ndarray:
    """[N, 2] velocities of the particles."""
    v = np.empty((len(p), 2))
    v[:, 0] = p[:, V] * np.cos(p[:, H])
    v[:, 1] = p[:, V] * np.sin(p[:, H])
    return v


def moments(p: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The weighted mean ``[x, y, vx, vy]`` and its 4 x 4 covariance."""
    s = np.empty((len(p), 4))
    s[:, :2] = p[:, :2]
    s[:, 2:] = velocity(p)
    mean = w @ s
    d = s - mean
    return mean, (d.T * w) @ d


def position_moments(p: np.ndarray, w: np.ndarray) -> tuple[tuple[float, float], list[list[float]]]:
    """The weighted mean position and its 2 x 2 covariance."""
    mx, my = float(w @ p[:, X]), float(w @ p[:, Y])
    dx, dy = p[:, X] - mx, p[:, Y] - my
    wx = w * dx
    xy = float(wx @ dy)
    return (mx, my), [[float(wx @ dx), xy], [xy, float((w * dy) @ dy)]]


def agreed_heading(p: np.ndarray, w: np.ndarray, resolved_var: float) -> float | None:
    """The weighted circular mean heading, when the cloud agrees on it: its circular variance
    ``-2 ln |mean of e^(ih)|`` below ``resolved_var``."""
    c, s = float(w @ np.cos(p[:, H])), float(w @ np.sin(p[:, H]))
    r = math.hypot(c, s)
    if r <= 0.0 or -2.0 * math.log(min(r, 1.0)) > resolved_var:
        return None
    return math.atan2(s, c)


def systematic(w: np.ndarray, n: int, u: float) -> np.ndarray:
    """Low-variance resampling: ``n`` indices drawn by one offset ``u`` in [0, 1)."""
    cum = np.cumsum(w)
    picks = (u + np.arange(n)) * (cum[-1] / n)
    return np.minimum(np.searchsorted(cum, picks, side="right"), len(w) - 1)


def empty(n: int) -> np.ndarray:
    """Room for ``n`` particles, column-major."""
    return np.empty((COLUMNS, n)).T


def chord(turn: np.ndarray) -> np.ndarray:
    """An arc's chord over its length, ``sin(turn / 2) / (turn / 2)`` (1 for a straight line)."""
    half = 0.5 * turn
    out = np.ones_like(half)
    bent = np.abs(half) > 1e-9
    out[bent] = np.sin(half[bent]) / half[bent]
    return out


def points(p: np.ndarray, w: np.ndarray, k: int) -> np.ndarray:
    """``k`` representative positions [k, 2] (a systematic draw at a fixed offset: no randomness
    spent), rounded to 0.1 mm for the answer's JSON."""
    return np.round(p[systematic(w, k, 0.5), :2], 4)
