"""Model building: a profile name -> a :class:`LocaliserNet` whose input transforms are fitted.

Two families share the :class:`LocaliserNet` frame: the paper's HyNN (min-max scaled features,
TINTO image; profiles ``paper``, ``compact``, ``tiny``) and the grid network (frame-normalised
CSI, antenna x subcarrier, delay-tap or angle-delay image; ``grid``, ``angle-delay``,
``grid-cartesian``, ``grid-delay``, ``grid-tiny``). :func:`new_model` builds the skeleton (also
what a checkpoint is loaded into), :func:`build_model` fits its scalers on a prepared split's
training rows.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import torch

from csi.features import FeatureLayout, n_features
from model_export.data import MinMaxFit
from model_export.defaults import PROFILE_NAMES
from model_export.gridnet import GRID_PROFILES, GridNet, GridProfile
from model_export.hynn import PROFILES, Branches, HyNN, LocaliserNet, MinMax, Profile, StdHead
from model_export.inputs import FrameNormaliser
from model_export.prepare import Prepared
from model_export.tinto import TintoMap, fit_tinto_map

#: Training rows TINTOlib sees to place the features (PCA of a [F, rows] table).
TINTO_FIT_ROWS = 500
#: Training rows the grid network's standardisation is fitted on (enough for 4 digits).
STANDARDISE_ROWS = 8192

AnyProfile = Profile | GridProfile


def get_profile(name: str) -> AnyProfile:
    if name in GRID_PROFILES:
        return GRID_PROFILES[name]
    if name in PROFILES:
        return PROFILES[name]
    raise ValueError(f"unknown profile {name!r}; expected one of {', '.join(PROFILE_NAMES)}")


def uses_tinto(profile: str, branches: Branches) -> bool:
    return isinstance(get_profile(profile), Profile) and branches != "mlp"


def new_model(
    profile: str,
    n_antennas: int,
    layout: FeatureLayout,
    branches: Branches = "hybrid",
    tinto_map: TintoMap | None = None,
) -> LocaliserNet:
    """The unfitted model of a profile: identity scalers, fresh weights, a std head."""
    spec = get_profile(profile)
    n = n_features(n_antennas)
    net: HyNN | GridNet
    if isinstance(spec, GridProfile):
        net = GridNet(n_antennas, spec, branches)
        inputs: torch.nn.Module = FrameNormaliser(layout, n_antennas, spec.inputs)
        n_embed = net.n_embed
    else:
        if tinto_map is None:
            if branches != "mlp":
                raise ValueError(f"profile {profile!r} with {branches!r} needs a TINTO map")
            tinto_map = TintoMap(np.zeros(n, np.int64), np.zeros(n, np.int64), np.ones((1, 1)), 1)
        net = HyNN(n, tinto_map, spec, branches)
        inputs, n_embed = MinMax(np.ones(n), np.zeros(n)), net.n_embed
    return LocaliserNet(inputs, net, MinMax(np.ones(2), np.zeros(2)), StdHead(n_embed))


def _chunks(prep: Prepared, rows: np.ndarray, size: int = 1024) -> Iterator[torch.Tensor]:
    for i in range(0, len(rows), size):
        yield torch.from_numpy(np.ascontiguousarray(prep.x[rows[i : i + size]]))


def fit_tinto(prep: Prepared, seed: int) -> TintoMap:
    rng = np.random.default_rng(seed)
    train = prep.split.train
    rows = np.sort(rng.choice(train, min(TINTO_FIT_ROWS, len(train)), False))
    # TINTOlib min-max scales internally, so raw rows place the features as scaled ones would.
    return fit_tinto_map(prep.x[rows])


@torch.no_grad()
def build_model(
    prep: Prepared, profile: str, branches: Branches = "hybrid", seed: int = 0
) -> LocaliserNet:
    """A fresh model of ``profile`` with every scaler fitted on ``prep``'s training rows."""
    tinto_map = fit_tinto(prep, seed) if uses_tinto(profile, branches) else None
    model = new_model(profile, prep.n_antennas, prep.layout, branches, tinto_map)
    train = prep.split.train
    if isinstance(model.net, GridNet):
        rng = np.random.default_rng(seed)
        rows = np.sort(rng.choice(train, min(STANDARDISE_ROWS, len(train)), False))
        normalise = model.inputs
        net = model.net
        net.standardise.fit(
            (net.columns(normalise(b)) for b in _chunks(prep, rows)),
            shared_scale=net.delay_taps is not None,
        )
        ad, image_std = model.net.angle_delay, model.net.image_standardise
        if ad is not None and image_std is not None:
            image_std.fit(torch.log(ad(normalise(b))) for b in _chunks(prep, rows))
    else:
        assert isinstance(model.inputs, MinMax)
        model.inputs.set(MinMaxFit.fit(prep.x[train]))
    model.target_unscaler.set(prep.target_scaler.inverse())
    return model
