import numpy as np
import pytest

from csi.channel import ChannelModel, ChannelParams
from csi.geometry import SQUARES_MM, grid_positions_mm
from csi.stats import (
    CORRELATION_OFFSETS_MM,
    REAL_ULA_BAND_EDGE_RATIO,
    REAL_ULA_REFERENCE,
    REAL_ULA_STRONGEST_WEAKEST_DB,
    realism_stats,
    reference_track_mm,
)
from csi.synthesis import synthesise_store


@pytest.fixture(scope="module")
def model():
    return ChannelModel()


def test_frames_have_the_dataset_shape_and_scale(model):
    h = model.csi(grid_positions_mm(100.0))
    assert h.shape == (676, 64, 100) and h.dtype == np.complex64
    assert np.abs(h).mean() == pytest.approx(0.5, rel=1e-3)


def test_measurement_noise_and_quantisation(model):
    p = np.array([[-800.0, 3400.0]])
    clean = model.csi(p)
    noisy = model.csi(p, np.random.default_rng(0))
    assert np.all(noisy.real * 256 == np.round(noisy.real * 256))
    snr = np.mean(np.abs(clean) ** 2) / np.mean(np.abs(noisy - clean) ** 2)
    assert 10 * np.log10(snr) == pytest.approx(25.0, abs=3.0)
    np.testing.assert_array_equal(noisy, model.csi(p, np.random.default_rng(0)))


def test_line_of_sight_phase_follows_the_path_length():
    los_only = ChannelModel(
        params=ChannelParams(
            reflection_order=0,
            n_scatterers=0,
            snr_db=None,
            quantise=False,
            gain_offset_std_db=0.0,
            common_delay_s=0.0,
        )
    )
    h = los_only.csi(np.array([[0.0, 2000.0]]))[0]
    # A far-field-free check: the phase slope across subcarriers is -2 pi df d / c, per antenna.
    slope = np.diff(np.unwrap(np.angle(h), axis=1), axis=1).mean(axis=1)
    antennas = np.array([[2205.0 - 70 * i, 0.0, 1000.0] for i in range(64)]) / 1000
    d = np.linalg.norm(antennas - np.array([0.0, 2.0, 0.5]), axis=1)
    np.testing.assert_allclose(slope, -2 * np.pi * 200e3 * d / 299_792_458.0, atol=1e-4)


def test_continuous_positions_differ_from_grid_neighbours(model):
    a, b = model.csi(np.array([[-800.0, 3400.0], [-797.5, 3400.0]]))
    assert 0 < np.linalg.norm(a - b) / np.linalg.norm(a) < 0.3


def test_bad_positions_are_refused(model):
    with pytest.raises(ValueError, match="positions must be"):
        model.csi(np.zeros((3, 4)))
    with pytest.raises(ValueError, match="NaN"):
        model.csi(np.array([[np.nan, 1.0]]))


@pytest.mark.slow  # trains, or synthesises a store
def test_store_is_deterministic_and_independent_of_the_chunk(tmp_path):
    positions = grid_positions_mm(100.0)[:600]
    a = synthesise_store(tmp_path / "a", positions_mm=positions, seed=3, chunk=256)
    b = synthesise_store(tmp_path / "b", positions_mm=positions, seed=3, chunk=512)
    c = synthesise_store(tmp_path / "c", positions_mm=positions, seed=4, chunk=256)
    np.testing.assert_array_equal(a.csi, b.csi)
    assert not np.array_equal(a.csi, c.csi)
    assert a.manifest["generator"]["pattern_exponent"] == ChannelParams().pattern_exponent


def test_default_grid_covers_the_four_squares(tiny_store):
    xy = tiny_store.xy_mm
    for (x0, x1), (y0, y1) in SQUARES_MM:
        inside = (xy[:, 0] >= x0) & (xy[:, 0] <= x1) & (xy[:, 1] >= y0) & (xy[:, 1] <= y1)
        assert inside.sum() == 26 * 26


def test_realism_within_the_bands_of_the_real_data(tmp_path):
    """Modulus statistics and ratios within 20 % of the real figures, correlations within 0.05."""
    store = synthesise_store(tmp_path / "track", positions_mm=reference_track_mm(5.0), seed=0)
    frames = np.asarray(store.csi)
    pairs = {o: (frames[: -o // 5], frames[o // 5 :]) for o in CORRELATION_OFFSETS_MM}
    stats = realism_stats(frames, pairs)
    for name, reference in REAL_ULA_REFERENCE.items():
        for ours, real in zip(stats.values[name], reference, strict=True):
            if name.startswith("corr"):
                assert abs(ours - real) <= 0.05, (name, ours, real)
            else:
                assert abs(ours / real - 1) <= 0.20, (name, ours, real)
    assert abs(stats.strongest_weakest_db / REAL_ULA_STRONGEST_WEAKEST_DB - 1) <= 0.20
    assert abs(stats.band_edge_ratio / REAL_ULA_BAND_EDGE_RATIO - 1) <= 0.20
