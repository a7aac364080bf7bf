"""The paper's HyNN: an MLP on the feature vector and a CNN on its TINTO image, one (x, y) head.

A :class:`~model_export.nets.localiser.Backbone` of a
:class:`~model_export.nets.localiser.LocaliserNet`, which adds the min-max scaling before it and
the un-scaling of the output after it. The paper trained one model per coordinate; one
two-output model halves the serving cost, and the ``paper`` profile keeps its layer widths.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass

import torch
from torch import nn

from model_export.nets.localiser import BRANCHES, Backbone, Branches
from model_export.nets.tinto import TintoLayer, TintoMap, TintoMode


@dataclass(frozen=True)
class Profile:
    """Layer widths of a HyNN; ``paper`` is the published network."""

    name: str
    mlp_widths: tuple[int, ...]
    conv_filters: tuple[int, ...]
    cnn_dense: tuple[int, ...]
    head: tuple[int, ...]
    mlp_dropout: float = 0.3
    conv_dropout: float = 0.25
    dense_dropout: float = 0.3

    def to_dict(self) -> dict[str, object]:
        return asdict(self)


PROFILES: dict[str, Profile] = {
    "paper": Profile(
        "paper",
        mlp_widths=(1024, 512, 256, 128, 64, 32, 16),
        conv_filters=(16, 32, 64, 64),
        cnn_dense=(256, 128, 64, 32),
        head=(64, 32, 16, 8),
    ),
    # Chosen by measurement for a 2-core CPU (docs/decisions/003-training-defaults.md): the first
    # dense layer (F wide) and the first conv block (35 x 35) dominate the cost, so those are the
    # narrowed ones.
    "compact": Profile(
        "compact",
        mlp_widths=(128, 64, 32, 16),
        conv_filters=(4, 8, 16, 16),
        cnn_dense=(64, 32),
        head=(32, 16, 8),
    ),
    # For tests and smoke runs: trains in seconds, predicts nonsense-but-finite positions.
    "tiny": Profile(
        "tiny",
        mlp_widths=(16, 8),
        conv_filters=(4, 4, 8, 8),
        cnn_dense=(16,),
        head=(8,),
    ),
}


def _mlp_tower(n_in: int, widths: Sequence[int], dropout: float) -> nn.Sequential:
    layers: list[nn.Module] = []
    for width in widths:
        layers += [nn.Linear(n_in, width), nn.ReLU(), nn.BatchNorm1d(width), nn.Dropout(dropout)]
        n_in = width
    return nn.Sequential(*layers)


def _conv_tower(
    filters: Sequence[int], kernel: int, pool: type[nn.Module], dropout: float
) -> nn.Sequential:
    layers: list[nn.Module] = []
    n_in = 1
    for n_out in filters:
        layers += [
            nn.Conv2d(n_in, n_out, kernel, padding="same"),
            nn.BatchNorm2d(n_out),
            nn.ReLU(),
            pool(2),
            nn.Dropout(dropout),
        ]
        n_in = n_out
    return nn.Sequential(*layers)


def _dense(n_in: int, widths: Sequence[int], act: type[nn.Module], dropout: float) -> nn.Sequential:
    layers: list[nn.Module] = []
    for width in widths:
        layers += [nn.Linear(n_in, width), act()]
        if dropout:
            layers.append(nn.Dropout(dropout))
        n_in = width
    return nn.Sequential(*layers)


class MlpBranch(nn.Module):
    """Two identical dense towers on the scaled feature vector, concatenated."""

    def __init__(self, n_features: int, profile: Profile) -> None:
        super().__init__()
        self.tower1 = _mlp_tower(n_features, profile.mlp_widths, profile.mlp_dropout)
        self.tower2 = _mlp_tower(n_features, profile.mlp_widths, profile.mlp_dropout)
        self.n_out = 2 * profile.mlp_widths[-1]

    def forward(self, v: torch.Tensor) -> torch.Tensor:
        return torch.cat([self.tower1(v), self.tower2(v)], dim=1)


class CnnBranch(nn.Module):
    """3x3/max-pool and 5x5/avg-pool towers on the TINTO image, then sigmoid dense layers."""

    def __init__(self, pixels: int, profile: Profile) -> None:
        super().__init__()
        f, p = profile.conv_filters, profile.conv_dropout
        self.tower1 = _conv_tower(f, 3, nn.MaxPool2d, p)
        self.tower2 = _conv_tower(f, 5, nn.AvgPool2d, p)
        side = pixels
        for _ in f:
            side //= 2
        flat = 2 * f[-1] * side * side
        self.dense = _dense(flat, profile.cnn_dense, nn.Sigmoid, profile.dense_dropout)
        self.n_out = profile.cnn_dense[-1]

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        both = torch.cat([self.tower1(image), self.tower2(image)], dim=1)
        return self.dense(torch.flatten(both, 1))


class HyNN(Backbone):
    """Scaled features -> scaled (x, y); ``branches`` selects the hybrid or one branch alone."""

    def __init__(
        self,
        n_features: int,
        tinto_map: TintoMap,
        profile: Profile,
        branches: Branches = "hybrid",
        tinto_mode: TintoMode = "scatter",
    ) -> None:
        super().__init__()
        if branches not in BRANCHES:
            raise ValueError(f"unknown branches {branches!r}; expected one of {BRANCHES}")
        self.branches = branches
        n_joined = 0
        self.mlp: MlpBranch | None = None
        self.cnn: CnnBranch | None = None
        self.tinto: TintoLayer | None = None
        if branches in ("hybrid", "mlp"):
            self.mlp = MlpBranch(n_features, profile)
            n_joined += self.mlp.n_out
        if branches in ("hybrid", "cnn"):
            self.tinto = TintoLayer(tinto_map, tinto_mode)
            self.cnn = CnnBranch(tinto_map.pixels, profile)
            n_joined += self.cnn.n_out
        self.head = _dense(n_joined, profile.head, nn.ReLU, 0.0)
        self.n_embed = profile.head[-1]
        self.out = nn.Linear(profile.head[-1], 2)

    def dense_inputs(self, v: torch.Tensor) -> torch.Tensor:
        """What the MLP branch reads (and k-NN is given): the min-max scaled features."""
        return v

    def columns(self, v: torch.Tensor) -> torch.Tensor:
        """What :meth:`embed_columns` reads: the scaled features as they are."""
        return v

    def embed_columns(self, v: torch.Tensor) -> torch.Tensor:
        return self.embed(v)

    def embed(self, v: torch.Tensor) -> torch.Tensor:
        """The head's last hidden layer (the uncertainty head reads it too)."""
        parts = []
        if self.mlp is not None:
            parts.append(self.mlp(v))
        if self.cnn is not None and self.tinto is not None:
            parts.append(self.cnn(self.tinto(v)))
        joined = parts[0] if len(parts) == 1 else torch.cat(parts, dim=1)
        return self.head(joined)

    def forward(self, v: torch.Tensor) -> torch.Tensor:
        return self.out(self.embed(v))
