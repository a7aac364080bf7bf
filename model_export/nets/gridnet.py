"""The default network: a hybrid of a dense branch on the frame and a CNN on its image.

Both branches read the frame after :class:`~model_export.nets.inputs.FrameNormaliser` (common phase
and gain removed), as its 100 subcarriers or its first delay taps (``grid-delay``, the default).
The dense branch sees it standardised; the image branch sees the same values as an antenna x
subcarrier (or tap) grid (two channels: real, imaginary), the taps' DFT over the antennas
(``angle-taps``: an angle x delay image) or the frame's angle-delay magnitudes.
One head joins them into (x, y), as the HyNN does.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Literal

import torch
from torch import nn

from csi.geometry import N_SUBCARRIERS
from model_export.defaults import by_antenna_count
from model_export.nets.inputs import (
    DELAY_TAPS,
    AngleDelay,
    AngleTaps,
    DelayTaps,
    InputKind,
    Standardise,
)
from model_export.nets.localiser import BRANCHES, Backbone, Branches

ImageKind = Literal["grid", "angle-delay", "angle-taps"]


@dataclass(frozen=True)
class GridProfile:
    """Inputs and widths of a :class:`GridNet`."""

    name: str
    inputs: InputKind = "normalised"
    image: ImageKind = "grid"
    dense_widths: tuple[int, ...] = (512, 256)
    conv_channels: tuple[int, int, int] = (16, 32, 32)
    image_width: int = 128
    head: int = 128
    #: Dropout after each dense layer by antenna count: ``(from_antennas, rate)`` pairs, the
    #: last one at or below the network's count applies: the small networks underfit and lose
    #: accuracy with dropout, the large ones (6,400 and 12,800 inputs for 13,500 training rows)
    #: need it on the spatial split (docs/decisions/003-training-defaults.md).
    dropout: tuple[tuple[int, float], ...] = ((8, 0.0), (32, 0.1))
    #: Share of training rows whose image-branch features the hybrid drops (:class:`RowDropout`),
    #: by antenna count as ``dropout``: the regulariser of the counts whose dense layers have no
    #: dropout, a loss where they have it (docs/decisions/003-training-defaults.md).
    branch_dropout: tuple[tuple[int, float], ...] = ((8, 0.3), (32, 0.0))
    #: Read the frame's delay taps -T..T (:class:`~model_export.nets.inputs.DelayTaps`) instead of
    #: its 100 subcarriers; ``None`` = the subcarriers.
    delay_half_width: int | None = None

    def dropout_at(self, n_antennas: int) -> float:
        return by_antenna_count(self.dropout, n_antennas)

    def branch_dropout_at(self, n_antennas: int) -> float:
        return by_antenna_count(self.branch_dropout, n_antennas)

    def to_dict(self) -> dict[str, object]:
        return asdict(self)


GRID_PROFILES: dict[str, GridProfile] = {
    "grid": GridProfile("grid"),
    "angle-delay": GridProfile("angle-delay", image="angle-delay"),
    "grid-cartesian": GridProfile("grid-cartesian", inputs="cartesian"),
    "grid-delay": GridProfile("grid-delay", delay_half_width=8),
    "angle-taps": GridProfile("angle-taps", image="angle-taps", delay_half_width=8),
    # For tests and smoke runs only (the default's inputs and image, narrow).
    "grid-tiny": GridProfile(
        "grid-tiny",
        image="angle-taps",
        dense_widths=(16,),
        conv_channels=(4, 4, 4),
        image_width=8,
        head=8,
        delay_half_width=2,
    ),
}


class RowDropout(nn.Module):
    """In training, zeroes a whole row of features with probability ``p`` (and scales the
    others by ``1 / (1 - p)``); the identity in evaluation, so exported graphs never see it.

    On the hybrid's image branch it makes the head place some frames from the dense branch
    alone, so it cannot come to lean on the image where the dense inputs say more.
    """

    def __init__(self, p: float) -> None:
        super().__init__()
        if not 0.0 <= p < 1.0:
            raise ValueError(f"row dropout must be in [0, 1), got {p}")
        self.p = p

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self.training or self.p == 0.0:
            return x
        keep = torch.rand(x.shape[0], 1, dtype=x.dtype, device=x.device) >= self.p
        return x * keep.to(x.dtype) / (1.0 - self.p)

    def extra_repr(self) -> str:
        return f"p={self.p}"


def _dense(n_in: int, widths: Sequence[int], dropout: float) -> nn.Sequential:
    layers: list[nn.Module] = []
    for width in widths:
        layers += [nn.Linear(n_in, width), nn.GELU(), nn.Dropout(dropout)]
        n_in = width
    return nn.Sequential(*layers)


class GridNet(Backbone):
    """Normalised frame pairs [B, A*100*2] -> scaled (x, y); ``branches`` as in the HyNN."""

    def __init__(self, n_antennas: int, profile: GridProfile, branches: Branches = "hybrid"):
        super().__init__()
        if branches not in BRANCHES:
            raise ValueError(f"unknown branches {branches!r}; expected one of {BRANCHES}")
        self.branches = branches
        self.n_antennas = n_antennas
        self.image_kind: ImageKind = profile.image
        dropout = profile.dropout_at(n_antennas)
        self.delay_taps: DelayTaps | None = None
        n_columns = N_SUBCARRIERS
        if profile.delay_half_width is not None:
            self.delay_taps = DelayTaps(n_antennas, profile.delay_half_width)
            n_columns = self.delay_taps.n_taps
        elif profile.image == "angle-taps":
            raise ValueError(f"profile {profile.name!r}: the angle-taps image needs delay taps")
        self.n_columns = n_columns
        n_features = 2 * n_antennas * n_columns
        self.standardise = Standardise((n_features,))
        n_joined = 0
        self.dense: nn.Sequential | None = None
        self.cnn: nn.Sequential | None = None
        self.angle_delay: AngleDelay | None = None
        self.angle_taps: AngleTaps | None = None
        self.image_standardise: Standardise | None = None
        if branches in ("hybrid", "mlp"):
            self.dense = _dense(n_features, profile.dense_widths, dropout)
            n_joined += profile.dense_widths[-1]
        if branches in ("hybrid", "cnn"):
            if profile.image == "angle-delay":
                self.angle_delay = AngleDelay(n_antennas)
                self.image_standardise = Standardise((1, n_antennas, DELAY_TAPS))
                shape = (1, n_antennas, DELAY_TAPS)
            else:
                if profile.image == "angle-taps":
                    self.angle_taps = AngleTaps(n_antennas, n_columns)
                shape = (2, n_antennas, n_columns)
            c1, c2, c3 = profile.conv_channels
            # Stride 2 from the first layer and ReLU: a full-resolution first layer and GELU
            # dominated a training step (docs/decisions/003-training-defaults.md).
            convs = nn.Sequential(
                nn.Conv2d(shape[0], c1, 3, stride=2, padding=1),
                nn.ReLU(),
                nn.Conv2d(c1, c2, 3, stride=2, padding=1),
                nn.ReLU(),
                nn.Conv2d(c2, c3, 3, stride=2, padding=1),
                nn.ReLU(),
                nn.Flatten(),
            )
            with torch.no_grad():
                flat = convs(torch.zeros(1, *shape)).shape[1]
            self.cnn = nn.Sequential(
                convs,
                nn.Linear(flat, profile.image_width),
                nn.GELU(),
                nn.Dropout(dropout),
            )
            if branches == "hybrid":
                self.cnn.append(RowDropout(profile.branch_dropout_at(n_antennas)))
            n_joined += profile.image_width
        self.head = nn.Sequential(nn.Linear(n_joined, profile.head), nn.GELU())
        self.n_embed = profile.head
        self.out = nn.Linear(profile.head, 2)

    def columns(self, pairs: torch.Tensor) -> torch.Tensor:
        """The frame as the network reads it: its subcarriers, or its delay taps (no weights:
        training computes it once per row, :meth:`embed_columns` does the rest)."""
        return pairs if self.delay_taps is None else self.delay_taps(pairs)

    def dense_inputs(self, pairs: torch.Tensor) -> torch.Tensor:
        """What the dense branch reads (and k-NN is given): the standardised frame."""
        return self.standardise(self.columns(pairs))

    def image(self, columns: torch.Tensor, features: torch.Tensor | None = None) -> torch.Tensor:
        """The image branch's input [B, C, A, columns] from the frame's :meth:`columns`: the
        standardised grid, its DFT over the antennas (``angle-taps``) or the angle-delay map
        (a profile without delay taps, whose columns are the frame's subcarriers).

        ``features``: the standardised columns when the caller has them already.
        """
        if self.angle_delay is not None and self.image_standardise is not None:
            return self.image_standardise(torch.log(self.angle_delay(columns)))
        if features is None:
            features = self.standardise(columns)
        if self.angle_taps is not None:
            return self.angle_taps(features)
        return features.reshape(-1, self.n_antennas, self.n_columns, 2).permute(0, 3, 1, 2)

    def embed_columns(self, columns: torch.Tensor) -> torch.Tensor:
        """The head's last hidden layer from the frame's :meth:`columns`."""
        parts = []
        features = self.standardise(columns)
        if self.dense is not None:
            parts.append(self.dense(features))
        if self.cnn is not None:
            parts.append(self.cnn(self.image(columns, features)))
        return self.head(parts[0] if len(parts) == 1 else torch.cat(parts, dim=1))

    def embed(self, pairs: torch.Tensor) -> torch.Tensor:
        return self.embed_columns(self.columns(pairs))

    def forward(self, pairs: torch.Tensor) -> torch.Tensor:
        return self.out(self.embed(pairs))
