import shutil

import numpy as np
import pytest

from csi.kuleuven import import_scenario
from csi.store import CsiStore, StoreError


def _scenario_from_real_samples(real_data, tmp_path, copies=4):
    """A tiny dataset folder in the real layout, of real sample files (positions made up)."""
    src = real_data / "ULA_lab_LoS"
    dst = tmp_path / "ULA_lab_LoS"
    (dst / "samples").mkdir(parents=True)
    shutil.copy(src / "antenna_positions.npy", dst)
    real = sorted((src / "samples").glob("channel_measurement_*.npy"))
    for i in range(copies * len(real)):
        shutil.copy(real[i % len(real)], dst / "samples" / f"channel_measurement_{i:06d}.npy")
    n = copies * len(real)
    users = np.stack([np.full(n, -1437.0), 1155.0 + 5 * np.arange(n), np.zeros(n)], axis=1)
    np.save(dst / "user_positions.npy", users)
    return dst, real


def test_real_samples_load_through_the_reader(real_data, tmp_path):
    scenario, real = _scenario_from_real_samples(real_data, tmp_path)
    store = import_scenario(scenario, tmp_path / "store", chunk=5)
    assert store.array == "ULA" and len(store) == 12
    assert store.manifest["source"] == "kuleuven"
    np.testing.assert_array_equal(store.csi[0], np.load(real[0]))
    np.testing.assert_array_equal(store.csi[4], np.load(real[1]))
    # The real files are quantised to 1/256, and the store keeps them bit for bit.
    assert np.all(np.asarray(store.csi).real * 256 == np.round(np.asarray(store.csi).real * 256))
    assert store.positions_mm.shape == (12, 3)


def test_an_import_stopped_by_a_bad_file_names_it_and_resumes(real_data, tmp_path):
    scenario, _ = _scenario_from_real_samples(real_data, tmp_path)
    bad = scenario / "samples" / "channel_measurement_000007.npy"
    good = np.load(bad)
    np.save(bad, np.zeros((64, 50), dtype=np.complex64))
    with pytest.raises(StoreError, match="channel_measurement_000007.npy: expected complex"):
        import_scenario(scenario, tmp_path / "store", chunk=5)
    with pytest.raises(StoreError, match="incomplete"):
        CsiStore.open(tmp_path / "store")
    np.save(bad, good)
    assert len(import_scenario(scenario, tmp_path / "store", chunk=5)) == 12


def test_missing_and_nan_samples_are_named(real_data, tmp_path):
    scenario, _ = _scenario_from_real_samples(real_data, tmp_path)
    (scenario / "samples" / "channel_measurement_000003.npy").unlink()
    with pytest.raises(StoreError, match="missing sample .*000003"):
        import_scenario(scenario, tmp_path / "a")
    h = np.full((64, 100), np.nan, dtype=np.complex64)
    np.save(scenario / "samples" / "channel_measurement_000003.npy", h)
    with pytest.raises(StoreError, match="000003.npy: contains NaN"):
        import_scenario(scenario, tmp_path / "b")


def test_a_folder_without_the_layout_is_refused(tmp_path):
    with pytest.raises(StoreError, match="no scenario folder"):
        import_scenario(tmp_path / "nope", tmp_path / "out")
    (tmp_path / "ULA_lab_LoS").mkdir()
    with pytest.raises(StoreError, match="has no antenna_positions.npy"):
        import_scenario(tmp_path / "ULA_lab_LoS", tmp_path / "out")
