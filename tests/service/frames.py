"""Client-side helpers for the tests: noisy CSI frames along routes, and the three body formats."""

from __future__ import annotations

from typing import Any

import msgpack
import numpy as np

from csi.channel import ChannelModel
from csi.features import to_features
from csi.geometry import antenna_indices

_CHANNEL = ChannelModel(array="ULA")


def frames_at(positions_mm: np.ndarray, n_antennas: int, seed: int = 0) -> np.ndarray:
    """Measured (noisy) complex CSI [N, A, 100] of the paper's ULA subset at some positions."""
    h = _CHANNEL.csi(np.asarray(positions_mm, dtype=float), rng=np.random.default_rng(seed))
    return h[:, list(antenna_indices("ULA", n_antennas))]


def csi_json(h: np.ndarray, form: str = "polar") -> dict[str, Any]:
    """One frame [A, 100] as the JSON ``csi`` object."""
    if form == "polar":
        return {"modulus": np.abs(h).tolist(), "argument": np.angle(h).tolist()}
    return {"real": h.real.tolist(), "imag": h.imag.tolist()}


def csi_msgpack(h: np.ndarray) -> dict[str, bytes]:
    """One frame as msgpack ``bin`` fields of little-endian float32."""
    return {
        "real": np.ascontiguousarray(h.real, dtype="<f4").tobytes(),
        "imag": np.ascontiguousarray(h.imag, dtype="<f4").tobytes(),
    }


def locate_msgpack(h: np.ndarray, **meta: Any) -> bytes:
    return msgpack.packb({**meta, "csi": csi_msgpack(h)})  # type: ignore[no-any-return]


def features_bytes(h: np.ndarray, layout: str = "polar") -> bytes:
    """Frames [..., A, 100] as the raw octet-stream body."""
    return to_features(h, layout).astype("<f4").tobytes()  # type: ignore[arg-type]


def straight_route_mm(start: tuple[float, float], step: tuple[float, float], n: int) -> np.ndarray:
    return np.asarray(start) + np.arange(n)[:, None] * np.asarray(step)
