"""Splits and scalers: train-only fitting, seeded, spatial blocks really held out."""

from __future__ import annotations

import numpy as np
import pytest

from csi.geometry import grid_positions_mm
from model_export.baselines import KnnRegressor
from model_export.data import BLOCK_MM, MinMaxFit, _block_ids, make_split
from model_export.metrics import error_covariance_mm2, localisation_metrics

XY = grid_positions_mm(50.0)[:, :2]


@pytest.mark.parametrize("kind", ["random", "spatial"])
def test_split_is_a_seeded_partition_near_85_10_5(kind: str) -> None:
    s = make_split(XY, kind, seed=3)  # type: ignore[arg-type]
    rows = np.concatenate([s.train, s.val, s.test])
    assert np.array_equal(np.sort(rows), np.arange(len(XY)))
    fractions = np.array([len(s.train), len(s.val), len(s.test)]) / len(XY)
    assert np.allclose(fractions, [0.85, 0.10, 0.05], atol=0.03)
    again = make_split(XY, kind, seed=3)  # type: ignore[arg-type]
    assert np.array_equal(again.test, s.test)
    assert not np.array_equal(make_split(XY, kind, seed=4).test, s.test)  # type: ignore[arg-type]


def test_spatial_split_holds_out_whole_blocks() -> None:
    s = make_split(XY, "spatial", seed=0)
    ids = _block_ids(XY, BLOCK_MM)
    assert not set(ids[s.test]) & set(ids[s.train])
    assert not set(ids[s.val]) & set(ids[s.train])

    # the nearest training point of a held-out point is much further than on a random split
    def nearest(test: np.ndarray, train: np.ndarray) -> float:
        d = np.linalg.norm(XY[test][:, None] - XY[train][None], axis=2)
        return float(d.min(axis=1).mean())

    r = make_split(XY, "random", seed=0)
    assert nearest(s.test, s.train) > 1.5 * nearest(r.test, r.train)


def test_minmax_is_sklearn_without_clipping() -> None:
    from sklearn.preprocessing import MinMaxScaler

    rng = np.random.default_rng(0)
    x = rng.normal(size=(50, 6)).astype(np.float32)
    x[:, 2] = 1.5  # constant column
    ours = MinMaxFit.fit(x)
    ref = MinMaxScaler().fit(x)
    assert np.allclose(ours.scale, ref.scale_) and np.allclose(ours.shift, ref.data_min_)
    assert np.allclose(ours.transform(x), ref.transform(x), atol=1e-6)
    at_min = ours.transform(x.min(axis=0, keepdims=True))
    assert np.all(at_min == 0.0)  # exactly: the TINTO count tests v > 0
    outside = np.full((1, 6), 100.0, dtype=np.float32)
    assert ours.transform(outside).max() > 1.0  # not clipped
    inv = ours.inverse()
    assert np.allclose(x, inv.transform(ours.transform(x)), atol=1e-4)


def test_metrics_and_covariance() -> None:
    truth = np.array([[0.0, 0.0], [10.0, 0.0], [0.0, 10.0], [10.0, 10.0]])
    pred = truth + np.array([[3.0, 4.0], [3.0, 4.0], [-3.0, -4.0], [-3.0, -4.0]])
    m = localisation_metrics(pred, truth)
    assert m["mean_error_mm"] == pytest.approx(5.0) and m["median_error_mm"] == pytest.approx(5.0)
    assert m["mae_x_mm"] == pytest.approx(3.0) and m["rmse_y_mm"] == pytest.approx(4.0)
    assert m["r2_x"] == pytest.approx(1 - 36 / 100)
    assert np.allclose(error_covariance_mm2(pred, truth), [[12.0, 16.0], [16.0, 64 / 3]])


def test_knn_picks_k_on_validation() -> None:
    rng = np.random.default_rng(0)
    y = rng.uniform(0, 1000, size=(400, 2))
    x = np.hstack([y / 1000, rng.normal(scale=0.05, size=(400, 3))])
    knn = KnnRegressor().fit(x[:300], y[:300])
    scores = knn.select(x[300:350], y[300:350])
    assert knn.k in knn.k_candidates and min(scores.values()) == pytest.approx(
        scores[f"k={knn.k}{' weighted' if knn.weighted else ''}"]
    )
    err = np.linalg.norm(knn.predict(x[350:]) - y[350:], axis=1).mean()
    assert err < 100.0
