"""Splits and scalers: train-only fitting, seeded, spatial blocks really held out."""

from __future__ import annotations

import numpy as np
import pytest

from csi.geometry import grid_positions_mm
from csi.noise import PolarNoise
from model_export.evaluate.baselines import KnnRegressor, NoiseLikelihoodFingerprint
from model_export.evaluate.metrics import error_covariance_mm2, localisation_metrics
from model_export.train.data import (
    BLOCK_MM,
    MinMaxFit,
    _block_ids,
    make_split,
    with_blocked_twins,
)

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


def _polar_rows(rng: np.random.Generator, n: int, elements: int) -> np.ndarray:
    rows = np.empty((n, 2 * elements), dtype=np.float32)
    rows[:, 0::2] = rng.uniform(0.0, 1.0, (n, elements))
    rows[:, 1::2] = rng.uniform(-np.pi, np.pi, (n, elements))
    return rows


def test_noise_likelihood_is_the_clipped_gaussian_density() -> None:
    """Against the density of csi.noise's model written element by element (scipy.stats)."""
    from scipy.stats import norm

    rng = np.random.default_rng(0)
    clean = _polar_rows(rng, 6, 40)
    lo, hi = float(clean[:, 0::2].min()), float(clean[:, 0::2].max())
    fraction = 0.3
    frames = PolarNoise((lo, hi), fraction)(clean[:3], rng)
    fp = NoiseLikelihoodFingerprint().fit(clean, np.zeros((6, 2)), (lo, hi))
    got = fp.log_likelihood(frames, fraction)
    s_mod, s_arg = fraction * (hi - lo), fraction * 2 * np.pi
    want = np.zeros_like(got)
    for i, frame in enumerate(frames.astype(np.float64)):
        for j, row in enumerate(clean.astype(np.float64)):
            for o, c in zip(frame[0::2], row[0::2], strict=True):
                if o <= lo:
                    want[i, j] += norm.logcdf((lo - c) / s_mod)
                elif o >= hi:
                    want[i, j] += norm.logsf((hi - c) / s_mod)
                else:
                    want[i, j] += norm.logpdf(o, c, s_mod)
            for o, c in zip(frame[1::2], row[1::2], strict=True):
                if o >= np.float32(np.pi):  # clipped at either end, read back as +pi
                    want[i, j] += np.logaddexp(
                        norm.logsf((np.pi - c) / s_arg), norm.logcdf((-np.pi - c) / s_arg)
                    )
                else:
                    want[i, j] += norm.logpdf(o, c, s_arg)
    clipped = (frames[:, 0::2] <= lo).any() and (frames[:, 1::2] >= np.float32(np.pi)).any()
    assert clipped  # both kinds of tail term are exercised
    # equal up to one constant per frame (the densities' normalisers)
    assert np.allclose(got - got[:, :1], want - want[:, :1], atol=1e-6)


def test_noise_likelihood_finds_the_surveyed_row_under_heavy_noise() -> None:
    rng = np.random.default_rng(1)
    clean = _polar_rows(rng, 200, 400)
    y = rng.uniform(0, 1000, size=(200, 2))
    lo, hi = float(clean[:, 0::2].min()), float(clean[:, 0::2].max())
    noise = PolarNoise((lo, hi), "high")
    fp = NoiseLikelihoodFingerprint().fit(clean, y, (lo, hi))
    with pytest.raises(RuntimeError, match="select"):
        fp.predict(clean[:1], 0.3)
    val = noise(clean[:50], rng)
    scores = fp.select(val, y[:50], 0.3)
    assert min(scores.values()) == scores[f"temperature={fp.temperature[0.3]}"]
    chunked = NoiseLikelihoodFingerprint(chunk=16).fit(clean, y, (lo, hi))  # 4 chunks of rows
    assert chunked.select(val, y[:50], 0.3) == pytest.approx(scores)
    err = np.linalg.norm(fp.predict(noise(clean[50:], rng), 0.3) - y[50:], axis=1)
    assert np.median(err) < 1.0  # the row itself (uniform guessing: ~500 mm)


@pytest.mark.parametrize("kind", ["random", "spatial"])
def test_blocked_rows_join_their_positions_part(kind: str) -> None:
    """A store's blocked rows (after its clear ones, at some of the same positions) go where
    their position's clear row went: the networks train on both; the blocked validation and
    test rows are kept apart, so early stopping and the model's covariance see clear rows."""
    twins = np.arange(0, len(XY), 3)
    xy = np.concatenate([XY, XY[twins]])
    clear = make_split(XY, kind, seed=3)  # type: ignore[arg-type]
    s = with_blocked_twins(clear, xy, len(XY))
    assert np.array_equal(s.val, clear.val) and np.array_equal(s.test, clear.test)
    twin_of = dict(zip(range(len(XY), len(xy)), twins, strict=True))
    trained = [r for r in s.train if r >= len(XY)]
    assert np.array_equal(s.train[s.train < len(XY)], clear.train)
    assert {twin_of[r] for r in trained} == set(clear.train) & set(twins)
    assert {twin_of[r] for r in s.val_blocked} == set(clear.val) & set(twins)
    assert {twin_of[r] for r in s.test_blocked} == set(clear.test) & set(twins)
    assert np.array_equal(s.std_rows, np.concatenate([clear.val, s.val_blocked]))
    assert s.sizes()["train_blocked"] == len(trained) and "val_blocked" not in clear.sizes()
