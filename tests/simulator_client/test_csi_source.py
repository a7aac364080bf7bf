"""CSI along a route: nine-neighbour association, channel mode, subsampling, noise ranges."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from csi.channel import ChannelModel
from csi.features import from_features
from csi.geometry import antenna_indices
from csi.store import CsiStore, StoreWriter
from simulator_client.csi_source import (
    PAPER_RATES_HZ,
    ChannelCsi,
    DatasetCsi,
    fit_noise,
    frame_steps,
    rate_for,
    route_frames,
)
from simulator_client.route import simulate


def test_nine_nearest_on_a_grid_point(tiny_store: CsiStore) -> None:
    source = DatasetCsi(tiny_store)
    grid = tiny_store.xy_mm
    p = grid[1000]
    (rows,) = source.neighbours(p[None])
    # 50 mm grid: the point itself, 4 at 50 mm, 4 at 70.7 mm; the radius grows to 75 mm.
    assert len(rows) == 9
    assert np.hypot(*(grid[rows] - p).T).max() == pytest.approx(50 * np.sqrt(2))
    h = source.csi(p[None], 8, np.random.default_rng(0))
    np.testing.assert_allclose(h[0], tiny_store.frames(rows, 8).mean(axis=0), rtol=1e-6)


def test_radius_grows_in_steps_until_nine_are_inside(tiny_store: CsiStore) -> None:
    source = DatasetCsi(tiny_store)
    grid = tiny_store.xy_mm
    p = grid[1000] + np.array([12.0, 31.0])
    d = np.hypot(*(grid - p).T)
    r = source.radius_mm(d)
    assert r % 5.0 == pytest.approx(0.0)
    assert (d <= r).sum() >= 9 > (d <= r - 5.0).sum()
    (rows,) = source.neighbours(p[None])
    np.testing.assert_array_equal(rows, np.flatnonzero(d <= r))


def test_complex_mean_keeps_the_phase_near_pi(tmp_path: Path) -> None:
    """Arguments just either side of +-pi: the complex mean points at pi, their mean at 0."""
    positions = np.array([[x, y] for x in (-5.0, 0.0, 5.0) for y in (-5.0, 0.0, 5.0)])
    eps = 0.1
    phase = np.where(np.arange(9) % 2 == 0, np.pi - eps, -np.pi + eps)
    h = np.exp(1j * phase)[:, None, None] * np.ones((1, 64, 100))
    writer = StoreWriter(tmp_path / "s", positions, array="ULA", antennas=range(64), source="test")
    writer.write(0, h.astype(np.complex64))
    store = writer.commit()
    mean = DatasetCsi(store).csi(np.zeros((1, 2)), 8, np.random.default_rng(0))
    expected = np.exp(1j * phase).mean()  # five at pi - eps, four at -pi + eps
    assert mean[0, 0, 0] == pytest.approx(expected, abs=1e-6)
    assert abs(np.angle(mean[0, 0, 0])) > np.pi - eps / 4
    naive = np.angle(h[:, 0, 0]).mean()  # the paper's way: averaging wrapped arguments
    assert abs(naive) < 0.5


def test_channel_mode_is_the_generator_at_the_exact_position() -> None:
    model = ChannelModel("ULA")
    xy = np.array([[-812.3, 3404.7], [-1001.1, 3002.9]])
    h = ChannelCsi(model).csi(xy, 16, np.random.default_rng(3))
    expected = model.csi(xy, np.random.default_rng(3))[:, list(antenna_indices("ULA", 16))]
    np.testing.assert_array_equal(h, expected)
    clean = ChannelCsi(model).csi(xy, 16, np.random.default_rng(4))
    assert not np.array_equal(h, clean)  # each draw has its own measurement noise


def test_frame_steps_follow_the_rate() -> None:
    route = simulate("TC1")
    steps = frame_steps(route, 5.0)
    assert len(steps) == 120  # 0, 0.2, ..., 23.8 s within the 23.994 s route
    due = np.arange(len(steps)) / 5.0
    assert (route.t_s[steps] <= due + 1e-9).all()
    assert (route.t_s[steps] > due - route.dt).all()
    assert len(frame_steps(route, None)) == len(route)
    assert rate_for(64, "paper") == PAPER_RATES_HZ[64] == 3.0
    assert rate_for(8, 2.5) == 2.5 and rate_for(8, "every") is None
    with pytest.raises(ValueError, match="positive"):
        frame_steps(route, 0.0)


def test_noise_range_is_fitted_on_the_store(tiny_store: CsiStore) -> None:
    noise = fit_noise(tiny_store, 8, "high")
    modulus = np.abs(tiny_store.frames(slice(None), 8))
    assert noise.modulus_range == pytest.approx((modulus.min(), modulus.max()))
    sampled = fit_noise(tiny_store, 8, "high", max_rows=500, chunk=100)
    lo, hi = noise.modulus_range
    assert lo <= sampled.modulus_range[0] <= sampled.modulus_range[1] <= hi


@pytest.mark.parametrize("level", ["none", "low", "medium", "high"])
def test_noisy_frames_stay_in_range(tiny_store: CsiStore, level: str) -> None:
    route = simulate("TC1")
    noise = fit_noise(tiny_store, 8, level)
    frames = route_frames(route, DatasetCsi(tiny_store), 8, noise, 5.0, np.random.default_rng(1))
    clean = route_frames(route, DatasetCsi(tiny_store), 8, None, 5.0, np.random.default_rng(1))
    assert frames.features.shape == (120, 8 * 200) and frames.features.dtype == np.float32
    lo, hi = noise.modulus_range
    modulus, argument = frames.features[:, 0::2], frames.features[:, 1::2]
    assert modulus.min() >= lo and modulus.max() <= hi
    assert argument.min() >= -np.pi and argument.max() <= np.pi
    diff = frames.features - clean.features
    if level == "none":
        np.testing.assert_array_equal(diff, 0)
    else:
        assert np.abs(diff).max() > 0
        # On mid-range input the spread is the level's share of each range (less where clipped).
        mid = np.zeros((200, 1600), dtype=np.float32)
        mid[:, 0::2] = (lo + hi) / 2
        noisy = noise(mid, np.random.default_rng(2))
        fraction = {"low": 0.1, "medium": 0.2, "high": 0.3}[level]
        mod_spread = noisy[:, 0::2].std() / (hi - lo)
        arg_spread = noisy[:, 1::2].std() / (2 * np.pi)
        assert 0.8 * fraction < mod_spread <= fraction * 1.02
        assert 0.8 * fraction < arg_spread <= fraction * 1.02
    np.testing.assert_allclose(frames.xy_m, route.xy_m[frames.steps])


def test_route_frames_features_decode_to_the_mean_csi(tiny_store: CsiStore) -> None:
    route = simulate("TC2")
    source = DatasetCsi(tiny_store)
    frames = route_frames(route, source, 16, None, 4.0, np.random.default_rng(0))
    h = from_features(frames.features, "polar").reshape(len(frames), 16, 100)
    expected = source.csi(route.xy_mm[frames.steps], 16, np.random.default_rng(0))
    np.testing.assert_allclose(h, expected, atol=1e-5)
    with pytest.raises(ValueError, match="antenna count"):
        route_frames(route, source, 12, None, 4.0, np.random.default_rng(0))
