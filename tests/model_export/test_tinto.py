"""The TINTO layer reproduces TINTOlib's own images (npy output) to 1e-6."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch

from csi.store import CsiStore
from model_export.nets.tinto import TintoLayer, TintoMap, blur_stamp, fit_tintolib


def test_blur_stamp_matches_the_documented_weights() -> None:
    stamp = blur_stamp()
    assert stamp.shape == (17, 17)
    assert stamp[8, 8] == 1.0
    assert np.count_nonzero(stamp) == 197
    assert set(np.unique(stamp[stamp > 0])) == {
        1.0,
        1 / 4,
        1 / 16,
        np.pi * 1 / (np.pi * 36),
        1 / 64,
    }


# F = 1600 and 12800; the 64-antenna layers, the same code at 8 x the features, are slow
@pytest.mark.parametrize("n_antennas", [8, pytest.param(64, marks=pytest.mark.slow)])
@pytest.mark.parametrize("mode", ["scatter", "dense"])
def test_layer_reproduces_tintolib_npy(
    tiny_store: CsiStore, tmp_path: Path, n_antennas: int, mode: str
) -> None:
    rng = np.random.default_rng(n_antennas)
    rows = np.sort(rng.choice(len(tiny_store), 300, replace=False))
    x = tiny_store.features(rows, n_antennas).astype(np.float64)
    fitted = fit_tintolib(x)
    frame = pd.DataFrame(x[:12], columns=[f"f{i}" for i in range(x.shape[1])])
    frame["target"] = 0.0
    fitted.transform(frame, str(tmp_path))
    expected = np.stack([np.load(p) for p in sorted((tmp_path / "images").glob("*.npy"))])
    assert expected.shape == (12, 35, 35)

    scaled = fitted.transformer.transform(frame.drop(columns="target"))
    layer = TintoLayer(TintoMap.from_tintolib(fitted), mode).double()  # type: ignore[arg-type]
    image = layer(torch.from_numpy(np.asarray(scaled))).numpy()[:, 0]
    assert np.abs(image - expected).max() <= 1e-6
    # float32 (what the model runs) stays close to the exact image too
    image32 = layer.float()(torch.from_numpy(np.asarray(scaled, dtype=np.float32))).numpy()[:, 0]
    assert np.abs(image32 - expected).max() <= 1e-5


def test_unscaled_out_of_range_values_are_not_clipped(tiny_store: CsiStore) -> None:
    x = tiny_store.features(slice(0, 200), 8).astype(np.float64)
    layer = TintoLayer(TintoMap.from_tintolib(fit_tintolib(x))).double()
    v = torch.full((1, x.shape[1]), -0.5, dtype=torch.float64)
    image = layer(v)
    assert image.min() < 0  # negative scaled values paint negative pixels, like TINTOlib
