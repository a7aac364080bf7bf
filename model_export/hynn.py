"""The HyNN: an MLP on the feature vector and a CNN on its TINTO image, one (x, y) head.

The whole path from raw features to millimetres is one module (:class:`LocaliserNet`) so that
the ONNX export is self-contained: min-max scaling, the TINTO image, the network, and the
un-scaling of the output to the dataset frame. The paper trained one model per coordinate; one
two-output model halves the serving cost, and the ``paper`` profile keeps its layer widths.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING, Literal

import numpy as np
import torch
from torch import nn

from model_export.data import MinMaxFit
from model_export.tinto import TintoLayer, TintoMap, TintoMode

if TYPE_CHECKING:
    from model_export.gridnet import GridNet

Branches = Literal["hybrid", "mlp", "cnn"]
BRANCHES: tuple[Branches, ...] = ("hybrid", "mlp", "cnn")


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
    # Chosen by measurement for a 2-core CPU (see the README): the first dense layer (F wide)
    # and the first conv block (35 x 35) dominate the cost, so those are the narrowed ones.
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


def get_profile(name: str) -> Profile:
    try:
        return PROFILES[name]
    except KeyError:
        raise ValueError(
            f"unknown profile {name!r}; expected one of {', '.join(PROFILES)}"
        ) from None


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


class HyNN(nn.Module):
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


class MinMax(nn.Module):
    """``(x - shift) * scale`` with fixed buffers (a fitted min-max scaler, or its inverse)."""

    scale: torch.Tensor
    shift: torch.Tensor

    def __init__(self, scale: np.ndarray, shift: np.ndarray) -> None:
        super().__init__()
        self.register_buffer("scale", torch.as_tensor(np.asarray(scale, dtype=np.float32)))
        self.register_buffer("shift", torch.as_tensor(np.asarray(shift, dtype=np.float32)))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.shift) * self.scale

    @torch.no_grad()
    def set(self, fitted: MinMaxFit) -> None:
        """Take a fitted scaler's parameters."""
        self.scale.copy_(torch.from_numpy(np.asarray(fitted.scale, dtype=np.float32)))
        self.shift.copy_(torch.from_numpy(np.asarray(fitted.shift, dtype=np.float32)))


#: The largest correlation the std head states: a covariance stays invertible.
MAX_CORRELATION = 0.98


class StdHead(nn.Module):
    """Per-axis 1-sigma (mm) of the position, and the correlation of its x and y errors, from
    the head's last hidden layer.

    ``softplus(W e + b) * scale`` for the stds and ``MAX_CORRELATION * tanh(w e + c)`` for the
    correlation: fitted by the Gaussian likelihood of held-out residuals and ``scale`` (mm per
    scaled unit, times a calibration factor) so that the 1- and 2-sigma ellipses hold their
    share of validation points (see uncertainty.py). ``correlated=False`` is the head of
    bundles made before the correlation (stds only, uncorrelated errors).
    """

    scale: torch.Tensor

    def __init__(self, n_in: int, correlated: bool = True) -> None:
        super().__init__()
        self.correlated = correlated
        self.linear = nn.Linear(n_in, 2)
        self.corr: nn.Linear | None = None
        if correlated:
            # made without drawing from torch's generator, so that the networks train as they
            # did before the correlation (the head is fitted after training, from zeros)
            self.corr = nn.utils.skip_init(nn.Linear, n_in, 1)
            with torch.no_grad():
                self.corr.weight.zero_()
                self.corr.bias.zero_()
        self.register_buffer("scale", torch.ones(2))

    def unit_std(self, embedding: torch.Tensor) -> torch.Tensor:
        return nn.functional.softplus(self.linear(embedding)) + 1e-4

    def correlation(self, embedding: torch.Tensor) -> torch.Tensor:
        """The x-y error correlation [B, 1] (zeros for an uncorrelated head)."""
        if self.corr is None:
            return embedding.new_zeros(embedding.shape[0], 1)
        return MAX_CORRELATION * torch.tanh(self.corr(embedding))

    def forward(self, embedding: torch.Tensor) -> torch.Tensor:
        return self.unit_std(embedding) * self.scale


class LocaliserNet(nn.Module):
    """Raw features [B, F] -> position [B, 2] in mm (and its 1-sigma): what a bundle contains.

    ``inputs`` turns raw features into what ``net`` reads (a min-max scaler for the HyNN, the
    frame normaliser for the grid network); ``net`` has ``embed``, ``out`` and
    ``dense_inputs``. With a ``std_head`` the forward pass returns ``(position, std)``, and
    ``(position, std, correlation)`` when the head is correlated.
    """

    def __init__(
        self,
        inputs: nn.Module,
        net: HyNN | GridNet,
        target_unscaler: MinMax,
        std_head: StdHead | None = None,
    ) -> None:
        super().__init__()
        self.inputs = inputs
        self.net = net
        self.target_unscaler = target_unscaler
        self.std_head = std_head

    def fixed(self, features: torch.Tensor) -> torch.Tensor:
        """Raw features through every transform without weights (the scaler, the frame
        normaliser, the delay taps): what training without augmentation computes once a row."""
        return self.net.columns(self.inputs(features))

    def scaled_fixed(self, fixed: torch.Tensor) -> torch.Tensor:
        """Scaled (x, y) from :meth:`fixed` rows."""
        return self.net.out(self.net.embed_columns(fixed))

    def scaled(self, features: torch.Tensor) -> torch.Tensor:
        """Scaled (x, y): what training fits."""
        return self.scaled_fixed(self.fixed(features))

    def dense_inputs(self, features: torch.Tensor) -> torch.Tensor:
        return self.net.dense_inputs(self.inputs(features))

    def embed(self, features: torch.Tensor) -> torch.Tensor:
        """The head's last hidden layer (the std head reads it)."""
        return self.net.embed_columns(self.fixed(features))

    def forward(self, features: torch.Tensor) -> torch.Tensor | tuple[torch.Tensor, ...]:
        embedding = self.embed(features)
        position = self.target_unscaler(self.net.out(embedding))
        head = self.std_head
        if head is None:
            return position
        if head.correlated:
            return position, head(embedding), head.correlation(embedding)
        return position, head(embedding)


def count_parameters(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


class NoiseGatedLocaliser(nn.Module):
    """Two localisers and a switch: clean frames go to ``clean``, noisy ones to ``expert``.

    No single network is best both on clean CSI and under the paper's noise (a network trained
    on noisy rows loses precision on clean ones, a clean one fails on noisy ones), and a frame
    says which it is: ``spread`` (:class:`model_export.inputs.DelaySpread`) above ``threshold``
    sends the row to the expert. Both return ``(position, std)`` (or ``(position, std,
    correlation)``, both alike); so does this module. Each
    row goes through its network only (gathered, then put back in order), so a batch costs
    about one network, not two.
    """

    threshold: torch.Tensor

    def __init__(
        self, spread: nn.Module, clean: LocaliserNet, expert: LocaliserNet, threshold: float
    ) -> None:
        super().__init__()
        self.spread = spread
        self.clean = clean
        self.expert = expert
        self.register_buffer("threshold", torch.tensor(float(threshold)))

    def noisy(self, features: torch.Tensor) -> torch.Tensor:
        """Which rows the expert answers: bool [B]."""
        return self.spread(features) > self.threshold

    def forward(self, features: torch.Tensor) -> tuple[torch.Tensor, ...]:
        noisy = self.noisy(features)
        clean_rows = torch.nonzero(~noisy).squeeze(1)
        expert_rows = torch.nonzero(noisy).squeeze(1)
        clean = self.clean(features.index_select(0, clean_rows))
        expert = self.expert(features.index_select(0, expert_rows))
        assert isinstance(clean, tuple) and isinstance(expert, tuple)
        order = torch.argsort(torch.cat([clean_rows, expert_rows]))
        return tuple(
            torch.cat([mine, theirs]).index_select(0, order)
            for mine, theirs in zip(clean, expert, strict=True)
        )


Localiser = LocaliserNet | NoiseGatedLocaliser


def positions(model: nn.Module, features: torch.Tensor) -> torch.Tensor:
    """The position output (mm) of a localiser, with or without its std output."""
    out = model(features)
    return out[0] if isinstance(out, tuple) else out
