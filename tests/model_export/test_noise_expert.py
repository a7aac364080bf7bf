"""The noise expert: the gate's statistic, its threshold, the routing, bundles with both nets."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from csi.bundle import BundleError
from csi.features import to_features
from csi.store import CsiStore
from hynn.cli import main
from model_export.bundle.checkpoint import CHECKPOINT_FILE, load_checkpoint
from model_export.bundle.export import FP32_FILE, ort_predict, ort_session, verify_bundle
from model_export.nets.inputs import LINE_OF_SIGHT_TAPS, SPREAD_ANTENNAS, DelaySpread
from model_export.nets.localiser import NoiseGatedLocaliser, positions
from model_export.pipeline import EXPERT_STATE_FILE, add_noise_expert, train_bundle
from model_export.train.augment import noisy_rows
from model_export.train.build import build_model
from model_export.train.noise_expert import delay_spread, fit_threshold, validate_levels
from model_export.train.prepare import Prepared, prepare


@pytest.fixture(scope="module")
def prep(tiny_store: CsiStore) -> Prepared:
    return prepare(tiny_store, 8)


def _numpy_spread(h: np.ndarray) -> np.ndarray:
    """Reference: numpy's inverse FFT over the subcarriers, energy outside taps -2..2."""
    energy = np.abs(np.fft.ifft(h, axis=-1)) ** 2
    near = energy[..., list(LINE_OF_SIGHT_TAPS)].sum(axis=(1, 2))
    return 1.0 - near / energy.sum(axis=(1, 2))


@pytest.mark.parametrize("layout", ["polar", "cartesian"])
def test_delay_spread_matches_numpys_inverse_fft(layout: str) -> None:
    rng = np.random.default_rng(0)
    h = (rng.normal(size=(16, 8, 100)) + 1j * rng.normal(size=(16, 8, 100))).astype(np.complex64)
    h[:4] = np.exp(2j * np.pi * rng.random((4, 8, 1)))  # flat frames: all energy in tap 0
    got = delay_spread(DelaySpread(layout, 8), to_features(h, layout))  # type: ignore[arg-type]
    np.testing.assert_allclose(got, _numpy_spread(h), atol=1e-5)
    assert np.all(got[:4] < 1e-5) and np.all(got[4:] > 0.8)  # white noise: 95 of 100 taps
    rotated = h * (3.0 * np.exp(0.7j))  # a common phase and gain change nothing
    again = delay_spread(DelaySpread(layout, 8), to_features(rotated, layout))  # type: ignore[arg-type]
    np.testing.assert_allclose(again, got, atol=1e-5)


def test_delay_spread_reads_evenly_spaced_antennas_only() -> None:
    rng = np.random.default_rng(1)
    h = (rng.normal(size=(4, 64, 100)) + 1j * rng.normal(size=(4, 64, 100))).astype(np.complex64)
    read = slice(0, 64, 64 // SPREAD_ANTENNAS)
    h[:, read] = 1.0  # clean on the antennas it reads, noise on the others
    got = delay_spread(DelaySpread("polar", 64), to_features(h, "polar"))
    np.testing.assert_allclose(got, _numpy_spread(h[:, read]), atol=1e-5)
    assert np.all(got < 1e-5)


def test_the_papers_noise_separates_from_clean_frames(prep: Prepared) -> None:
    rows = prep.split.test
    spread = DelaySpread(prep.layout, 8)
    clean = delay_spread(spread, prep.x[rows])
    low = delay_spread(spread, noisy_rows(prep, rows, "low"))
    assert clean.max() < 0.1 and low.min() > 0.15  # measured shares: <= 0.05 and >= 0.22
    threshold = fit_threshold(clean, low)
    assert clean.max() < threshold < low.min()


def test_fit_threshold_is_the_geometric_middle() -> None:
    clean, noisy = np.full(1000, 0.01), np.full(1000, 0.4)
    assert fit_threshold(clean, noisy) == pytest.approx(np.sqrt(0.01 * 0.4))


def test_expert_levels_are_noisy_levels() -> None:
    assert validate_levels(["high", "low"]) == ("high", "low")
    for bad in ([], ["none"], ["loud"]):
        with pytest.raises(ValueError, match="noise expert levels"):
            validate_levels(bad)


def test_each_row_is_answered_by_the_network_its_spread_picks(prep: Prepared) -> None:
    torch.manual_seed(0)
    clean, expert = build_model(prep, "grid-tiny"), build_model(prep, "grid-tiny", seed=1)
    for net in (clean, expert):  # a correlation to tell the two apart (a fresh head states 0)
        assert net.std_head is not None and net.std_head.corr is not None
        torch.nn.init.normal_(net.std_head.corr.weight)
    gated = NoiseGatedLocaliser(DelaySpread(prep.layout, 8), clean, expert, 0.12).eval()
    rows = prep.split.test[:32]
    mixed = prep.x[rows].copy()
    mixed[::2] = noisy_rows(prep, rows[::2], "medium")
    x = torch.from_numpy(mixed)
    with torch.no_grad():
        noisy = gated.noisy(x).numpy()
        got_pos, got_std, got_corr = gated(x)
        pos_c, std_c, corr_c = clean(x)
        pos_e, std_e, corr_e = expert(x)
    np.testing.assert_array_equal(noisy, np.arange(32) % 2 == 0)
    np.testing.assert_array_equal(got_pos[noisy], pos_e[noisy])
    np.testing.assert_array_equal(got_pos[~noisy], pos_c[~noisy])
    np.testing.assert_array_equal(got_std[noisy], std_e[noisy])
    np.testing.assert_array_equal(got_corr[noisy], corr_e[noisy])
    np.testing.assert_array_equal(got_corr[~noisy], corr_c[~noisy])
    assert not torch.equal(pos_c, pos_e)
    assert not torch.equal(corr_c, corr_e)  # the test would prove nothing with equal networks
    torch.testing.assert_close(positions(gated, x), got_pos)


@pytest.mark.slow  # trains, or synthesises a store
def test_a_default_bundle_has_the_expert_and_the_gate_in_its_graph(
    tiny_store: CsiStore, tmp_path: Path
) -> None:
    bundle = train_bundle(
        tiny_store, 8, tmp_path, profile="grid-tiny", epochs=2, progress=False, threads=1
    )
    m = verify_bundle(bundle)
    expert = m.training["noise_expert"]
    assert expert["levels"] == ["low", "medium", "high"] and expert["epochs_run"] == 2
    spread = expert["spread"]
    assert spread["clean_max"] < expert["threshold"] < spread["low_min"]
    shares = {
        level: m.test_metrics["noise"][level]["expert_share"] for level in m.test_metrics["noise"]
    }
    assert shares == {"none": 0.0, "low": 1.0, "medium": 1.0, "high": 1.0}
    assert not (bundle / EXPERT_STATE_FILE).exists()
    model, _ = load_checkpoint(bundle / CHECKPOINT_FILE)
    assert isinstance(model, NoiseGatedLocaliser)
    prep = prepare(tiny_store, 8)
    raw = noisy_rows(prep, prep.split.test[:64], "high")
    with torch.no_grad():
        expected = model.expert(torch.from_numpy(raw))[0].numpy()
    got = ort_predict(ort_session(bundle / FP32_FILE), raw)
    np.testing.assert_allclose(got, expected, atol=0.1)  # the graph routes noisy rows too


@pytest.mark.slow  # trains, or synthesises a store
def test_add_noise_expert_to_a_one_network_bundle(tiny_store: CsiStore, tmp_path: Path) -> None:
    bundle = train_bundle(
        tiny_store, 8, tmp_path, profile="grid-tiny", epochs=1, progress=False,
        threads=1, noise_expert=(),
    )  # fmt: skip
    before = verify_bundle(bundle)
    assert "noise_expert" not in before.training
    clean, _ = load_checkpoint(bundle / CHECKPOINT_FILE)
    add_noise_expert(bundle, tiny_store, ("high",), epochs=1, progress=False, threads=1)
    after = verify_bundle(bundle)
    assert after.training["noise_expert"]["levels"] == ["high"]
    assert after.training["history"] == before.training["history"]
    model, _ = load_checkpoint(bundle / CHECKPOINT_FILE)
    assert isinstance(model, NoiseGatedLocaliser)
    for key, value in clean.state_dict().items():  # the clean network is the one trained
        torch.testing.assert_close(model.clean.state_dict()[key], value)
    with pytest.raises(BundleError, match="already has a noise expert"):
        add_noise_expert(bundle, tiny_store, ("high",), epochs=1, progress=False)


@pytest.mark.slow  # trains, or synthesises a store
def test_add_noise_expert_refuses_another_store(
    tiny_store: CsiStore, tmp_path: Path, tmp_path_factory: pytest.TempPathFactory
) -> None:
    from csi.synthesis import synthesise_store

    bundle = train_bundle(
        tiny_store, 8, tmp_path, profile="tiny", epochs=1, progress=False, noise_expert=()
    )
    other = synthesise_store(tmp_path_factory.mktemp("other") / "s", pitch_mm=100.0, seed=1)
    with pytest.raises(ValueError, match="not trained on the store"):
        add_noise_expert(bundle, other, epochs=1, progress=False)
    argv = ["add-noise-expert", str(bundle), "--data", str(other.path), "--epochs", "1"]
    assert main(argv) == 2
