"""Inputs a network can learn from, computed inside the graph from the raw features clients send.

Clients send the flat vector of :mod:`csi.features` (modulus/argument or real/imaginary per
antenna and subcarrier). The array is not phase-calibrated and every frame has its own common
phase and gain, and the polar argument wraps at +-pi, so the raw vector is a poor fingerprint.
:class:`FrameNormaliser` rebuilds the complex frame and removes the common phase and gain;
:class:`DelayTaps` keeps its first delay taps and :class:`AngleTaps` turns those into an
angle x delay image; :class:`AngleDelay` gives a frame's angle-delay magnitudes, and
:class:`DelaySpread` measures how much of a frame's energy lies away from the line of sight
(how noisy it is). All are plain tensor algebra (cos, sin, sums, constant matrix products),
so they export to ONNX with the network.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Literal

import numpy as np
import torch
from torch import nn

from csi.features import FeatureLayout
from csi.geometry import N_SUBCARRIERS

InputKind = Literal["normalised", "cartesian"]
INPUT_KINDS: tuple[InputKind, ...] = ("normalised", "cartesian")
#: Delay taps of the angle-delay map kept (the line of sight and the first reflections).
DELAY_TAPS = 24
_EPS = 1e-12


def to_complex(raw: torch.Tensor, layout: FeatureLayout, n_antennas: int) -> torch.Tensor:
    """Raw features [B, A*100*2] -> real and imaginary parts [B, A, 100, 2]."""
    pairs = raw.reshape(-1, n_antennas, N_SUBCARRIERS, 2)
    if layout == "cartesian":
        return pairs
    modulus, argument = pairs[..., 0], pairs[..., 1]
    return torch.stack([modulus * torch.cos(argument), modulus * torch.sin(argument)], dim=-1)


class FrameNormaliser(nn.Module):
    """Raw features -> the frame as real/imaginary pairs [B, A*100*2], in feature order.

    ``normalised``: multiplied by the conjugate phase of the frame's complex sum and divided by
    its RMS modulus, so a common phase rotation or gain of the frame changes nothing.
    ``cartesian``: real and imaginary parts only (the ablation's middle step).
    """

    def __init__(self, layout: FeatureLayout, n_antennas: int, kind: InputKind) -> None:
        super().__init__()
        if kind not in INPUT_KINDS:
            raise ValueError(f"unknown input kind {kind!r}; expected one of {INPUT_KINDS}")
        self.layout: FeatureLayout = layout
        self.n_antennas = n_antennas
        self.kind: InputKind = kind

    def forward(self, raw: torch.Tensor) -> torch.Tensor:
        # the frame's elements as one axis of (re, im) pairs: sums over one axis, and the polar
        # layout's power straight from its moduli: cheaper than the same algebra on
        # [B, A, 100, 2] views (docs/decisions/003-training-defaults.md)
        width = 2 * self.n_antennas * N_SUBCARRIERS
        if self.layout == "cartesian" and self.kind == "cartesian":
            return raw.reshape(-1, width)
        pairs = raw.reshape(-1, self.n_antennas * N_SUBCARRIERS, 2)
        if self.layout == "cartesian":
            re, im = pairs[..., 0], pairs[..., 1]
            power = re * re + im * im
        else:
            modulus, argument = pairs[..., 0], pairs[..., 1]
            re, im = modulus * torch.cos(argument), modulus * torch.sin(argument)
            power = modulus * modulus
        if self.kind == "normalised":
            sr = re.sum(dim=1, keepdim=True)
            si = im.sum(dim=1, keepdim=True)
            rms = torch.sqrt(power.mean(dim=1, keepdim=True) + _EPS)
            scale = torch.sqrt(sr * sr + si * si + _EPS) * rms
            c, s = sr / scale, si / scale
            re, im = re * c + im * s, im * c - re * s
        return torch.stack([re, im], dim=-1).reshape(-1, width)


def _dft(n: int, sign: float) -> tuple[np.ndarray, np.ndarray]:
    k = np.arange(n)
    w = np.exp(sign * 2j * np.pi * np.outer(k, k) / n) / np.sqrt(n)
    return w.real.astype(np.float32), w.imag.astype(np.float32)


def delay_columns(taps: Iterable[int]) -> tuple[np.ndarray, np.ndarray]:
    """Columns of the unitary inverse DFT over the subcarriers for ``taps`` (negative ones wrap):
    ``h @ (re + j im)`` are those delay taps of a frame ``h`` [..., 100]."""
    fs_re, fs_im = _dft(N_SUBCARRIERS, 1.0)
    cols = [t % N_SUBCARRIERS for t in taps]
    return np.ascontiguousarray(fs_re[:, cols]), np.ascontiguousarray(fs_im[:, cols])


def complex_matmul(
    re: torch.Tensor, im: torch.Tensor, m_re: torch.Tensor, m_im: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """``(re + j im) @ (m_re + j m_im)`` as four real products."""
    return (
        torch.matmul(re, m_re) - torch.matmul(im, m_im),
        torch.matmul(re, m_im) + torch.matmul(im, m_re),
    )


class AngleDelay(nn.Module):
    """Frame pairs [B, A*100*2] -> angle-delay magnitudes [B, 1, A, DELAY_TAPS].

    A DFT over the antennas (angle) and an inverse DFT over the subcarriers (delay): the line of
    sight becomes a peak whose angle and delay move smoothly with the position.
    """

    fa_re: torch.Tensor
    fa_im: torch.Tensor
    fs_re: torch.Tensor
    fs_im: torch.Tensor

    def __init__(self, n_antennas: int, taps: int = DELAY_TAPS) -> None:
        super().__init__()
        self.n_antennas = n_antennas
        fa_re, fa_im = _dft(n_antennas, -1.0)
        fs_re, fs_im = delay_columns(range(taps))
        self.register_buffer("fa_re", torch.from_numpy(fa_re))
        self.register_buffer("fa_im", torch.from_numpy(fa_im))
        self.register_buffer("fs_re", torch.from_numpy(fs_re))
        self.register_buffer("fs_im", torch.from_numpy(fs_im))

    def forward(self, pairs: torch.Tensor) -> torch.Tensor:
        h = pairs.reshape(-1, self.n_antennas, N_SUBCARRIERS, 2)
        re, im = h[..., 0], h[..., 1]
        # angle: F_A @ H, then delay: (F_A H) @ F_S (complex products as four real ones)
        ar, ai = complex_matmul(self.fa_re, self.fa_im, re, im)
        dr, di = complex_matmul(ar, ai, self.fs_re, self.fs_im)
        return torch.sqrt(dr * dr + di * di + _EPS).unsqueeze(1)


#: Delay taps around tap 0 that hold a clean frame's line of sight and first reflections, in
#: the synthetic channel and in the real samples alike (docs/decisions/003-training-defaults.md).
LINE_OF_SIGHT_TAPS = (-2, -1, 0, 1, 2)


#: Antennas the spread is measured on, evenly spaced over the array (edge elements see more
#: delay spread than central ones): the noise is independent per element, so a few antennas'
#: elements estimate the share as well as all of them (docs/decisions/003-training-defaults.md).
SPREAD_ANTENNAS = 8


class DelayTaps(nn.Module):
    """Frame pairs [B, A*100*2] -> the frame's delay taps -T..T as pairs [B, A*(2T+1)*2].

    The 100 subcarriers span 20 MHz, so one delay tap is 50 ns (15 m of path): the line of sight
    and a room's reflections fall into the first taps, with the leakage of delays between taps
    decaying around them. Keeping 2T+1 taps keeps that and drops the rest of the band's white
    measurement noise, and shrinks what the first dense layer reads by 100 / (2T+1).
    """

    fs_re: torch.Tensor
    fs_im: torch.Tensor
    pair_matrix: torch.Tensor

    def __init__(self, n_antennas: int, half_width: int) -> None:
        super().__init__()
        if not 0 <= half_width < N_SUBCARRIERS // 2:
            limit = N_SUBCARRIERS // 2
            raise ValueError(f"delay half-width must be in [0, {limit}), got {half_width}")
        self.n_antennas = n_antennas
        self.n_taps = 2 * half_width + 1
        fs_re, fs_im = delay_columns(range(-half_width, half_width + 1))
        self.register_buffer("fs_re", torch.from_numpy(fs_re))
        self.register_buffer("fs_im", torch.from_numpy(fs_im))
        # The complex product as one real one on the pairs as they lie (re, im per subcarrier
        # in, re, im per tap out), cheaper than four products on strided halves
        # (docs/decisions/003-training-defaults.md). fs_re, fs_im stay: bundles' checkpoints hold
        # them.
        pair = np.zeros((2 * N_SUBCARRIERS, 2 * self.n_taps), np.float32)
        pair[0::2, 0::2], pair[1::2, 0::2] = fs_re, -fs_im
        pair[0::2, 1::2], pair[1::2, 1::2] = fs_im, fs_re
        self.register_buffer("pair_matrix", torch.from_numpy(pair), persistent=False)

    def forward(self, pairs: torch.Tensor) -> torch.Tensor:
        taps = torch.matmul(pairs.reshape(-1, 2 * N_SUBCARRIERS), self.pair_matrix)
        return taps.reshape(-1, self.n_antennas * self.n_taps * 2)


class AngleTaps(nn.Module):
    """Standardised delay-tap pairs [B, A*T*2] -> their DFT over the antennas [B, 2, A, T].

    A uniform linear array's DFT over its elements turns each path into a peak, its angle of
    arrival the row and its delay the column, where the antenna x tap grid spreads the path
    over every element as a phase ramp. The DFT is unitary, so with one shared input scale the
    image keeps the dense inputs' scale; the two channels are its real and imaginary parts.
    """

    fa_re: torch.Tensor
    fa_im: torch.Tensor

    def __init__(self, n_antennas: int, n_taps: int) -> None:
        super().__init__()
        self.n_antennas, self.n_taps = n_antennas, n_taps
        fa_re, fa_im = _dft(n_antennas, -1.0)
        self.register_buffer("fa_re", torch.from_numpy(fa_re))
        self.register_buffer("fa_im", torch.from_numpy(fa_im))

    def forward(self, taps: torch.Tensor) -> torch.Tensor:
        # antennas last and contiguous: one [B*T, A] x [A, A] product per part (the DFT matrix
        # is symmetric); strided views make the products far slower
        # (docs/decisions/003-training-defaults.md)
        h = taps.reshape(-1, self.n_antennas, self.n_taps, 2).permute(3, 0, 2, 1).contiguous()
        ar, ai = complex_matmul(h[0], h[1], self.fa_re, self.fa_im)
        # contiguous: cheaper for the CNN that reads it (docs/decisions/003-training-defaults.md)
        return torch.stack([ar, ai], dim=1).transpose(2, 3).contiguous()


class DelaySpread(nn.Module):
    """Raw features [B, F] -> share of each frame's energy outside the line-of-sight taps [B].

    An inverse DFT over the subcarriers (unitary, so the frame's energy is unchanged) of only
    the taps in :data:`LINE_OF_SIGHT_TAPS`, on :data:`SPREAD_ANTENNAS` of the antennas: a
    clean frame keeps nearly all of its energy there, while the paper's noise spreads evenly
    over all 100 taps (docs/decisions/003-training-defaults.md). Common phase and gain change
    nothing.
    """

    fs_re: torch.Tensor
    fs_im: torch.Tensor

    def __init__(self, layout: FeatureLayout, n_antennas: int) -> None:
        super().__init__()
        self.layout: FeatureLayout = layout
        self.n_antennas = n_antennas
        self.stride = max(1, n_antennas // SPREAD_ANTENNAS)
        self.n_read = len(range(0, n_antennas, self.stride))
        fs_re, fs_im = delay_columns(LINE_OF_SIGHT_TAPS)
        self.register_buffer("fs_re", torch.from_numpy(fs_re))
        self.register_buffer("fs_im", torch.from_numpy(fs_im))

    def forward(self, raw: torch.Tensor) -> torch.Tensor:
        per_antenna = raw.reshape(-1, self.n_antennas, 2 * N_SUBCARRIERS)  # antenna-major
        h = to_complex(per_antenna[:, :: self.stride], self.layout, self.n_read)
        re, im = h[..., 0], h[..., 1]
        dr, di = complex_matmul(re, im, self.fs_re, self.fs_im)
        near = (dr * dr + di * di).sum(dim=(1, 2))
        total = (re * re + im * im).sum(dim=(1, 2))
        return 1.0 - near / (total + _EPS)


class Standardise(nn.Module):
    """``(x - mean) / std`` with buffers fitted on training rows (see :func:`fit_standardise`)."""

    mean: torch.Tensor
    std: torch.Tensor

    def __init__(self, shape: tuple[int, ...]) -> None:
        super().__init__()
        self.register_buffer("mean", torch.zeros(shape))
        self.register_buffer("std", torch.ones(shape))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.mean) / self.std

    @torch.no_grad()
    def fit(self, batches: Iterable[torch.Tensor], shared_scale: bool = False) -> Standardise:
        """Per-element mean and standard deviation over all rows of ``batches`` (one pass).

        ``shared_scale``: one standard deviation for every element (their RMS), so elements
        keep their relative energy -- delay taps far from the line of sight hold little of it,
        and scaling each to unit variance would make them weigh as much as those that do.
        """
        total, s1, s2 = 0, torch.zeros(()), torch.zeros(())
        for b in batches:
            b64 = b.double()
            total += len(b64)
            s1 = s1 + b64.sum(dim=0)
            s2 = s2 + (b64 * b64).sum(dim=0)
        mean = s1 / total
        var = (s2 / total - mean * mean).clamp_min(0.0)
        if shared_scale:
            var = var.mean().expand_as(var)
        self.mean.copy_(mean.float())
        self.std.copy_(torch.sqrt(var).clamp_min(1e-6).float())
        return self
