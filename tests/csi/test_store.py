import json

import numpy as np
import pytest

from csi.store import MANIFEST_FILE, CsiStore, StoreError, StoreWriter, partial_path


def _frames(n, a=64, seed=0):
    rng = np.random.default_rng(seed)
    return (rng.normal(size=(n, a, 100)) + 1j * rng.normal(size=(n, a, 100))).astype(np.complex64)


def _positions(n):
    return np.stack([np.arange(n, dtype=float) * 5, np.full(n, 1155.0)], axis=1)


def _writer(out, n=10, **kw):
    return StoreWriter(out, _positions(n), array="ULA", antennas=range(64), source="test", **kw)


def test_write_then_read_back(tmp_path):
    h = _frames(10)
    w = _writer(tmp_path / "s")
    w.write(0, h[:4])
    w.write(4, h[4:])
    store = w.commit()
    assert len(store) == 10 and store.array == "ULA"
    np.testing.assert_array_equal(store.csi, h)
    np.testing.assert_array_equal(store.xy_mm, _positions(10))
    assert isinstance(store.csi, np.memmap)  # random access without loading it all
    store.verify()
    assert not partial_path(tmp_path / "s").exists()


def test_an_interrupted_write_never_looks_complete_and_resumes(tmp_path):
    h = _frames(10)
    w = _writer(tmp_path / "s")
    w.write(0, h[:6])
    del w  # the process dies here
    with pytest.raises(StoreError, match="interrupted run left it incomplete"):
        CsiStore.open(tmp_path / "s")
    resumed = _writer(tmp_path / "s")
    assert resumed.rows_done == 6
    resumed.write(6, h[6:])
    np.testing.assert_array_equal(resumed.commit().csi, h)


def test_a_different_request_does_not_resume_stale_rows(tmp_path):
    w = _writer(tmp_path / "s")
    w.write(0, _frames(6))
    assert _writer(tmp_path / "s", n=12).rows_done == 0


def test_commit_refuses_an_incomplete_store(tmp_path):
    w = _writer(tmp_path / "s")
    w.write(0, _frames(3))
    with pytest.raises(StoreError, match="3 of 10 rows"):
        w.commit()


@pytest.mark.parametrize(
    ("block", "start", "message"),
    [
        (_frames(2, a=8), 0, "does not fit"),
        (_frames(2), 4, "in order"),
        (np.full((2, 64, 100), np.nan, dtype=np.complex64), 0, "NaN"),
    ],
)
def test_bad_blocks_are_refused(tmp_path, block, start, message):
    with pytest.raises(StoreError, match=message):
        _writer(tmp_path / "s").write(start, block)


def test_existing_store_is_not_overwritten_by_accident(tmp_path):
    w = _writer(tmp_path / "s", n=2)
    w.write(0, _frames(2))
    w.commit()
    with pytest.raises(StoreError, match="already exists"):
        _writer(tmp_path / "s", n=2)
    assert _writer(tmp_path / "s", n=2, overwrite=True).rows_done == 0


def test_corruption_is_detected(tmp_path):
    w = _writer(tmp_path / "s", n=2)
    w.write(0, _frames(2))
    store = w.commit()
    with open(store.path / "csi.npy", "r+b") as f:
        f.seek(-8, 2)
        f.write(b"\x01" * 8)
    with pytest.raises(StoreError, match="sha256"):
        CsiStore.open(store.path).verify()
    manifest = json.loads((store.path / MANIFEST_FILE).read_text())
    manifest["n_positions"] = 3
    (store.path / MANIFEST_FILE).write_text(json.dumps(manifest))
    with pytest.raises(StoreError, match="manifest says"):
        CsiStore.open(store.path)


def test_antenna_subsets(tiny_store):
    assert tiny_store.columns_for(8).tolist() == list(range(28, 36))
    f = tiny_store.features(slice(0, 3), 8)
    assert f.shape == (3, 1600) and f.dtype == np.float32
    np.testing.assert_allclose(f[:, 0], np.abs(tiny_store.csi[:3, 28, 0]), rtol=1e-6)


def test_a_subset_store_refuses_other_subsets(tmp_path):
    w = StoreWriter(
        tmp_path / "s", _positions(2), array="ULA", antennas=range(28, 36), source="test"
    )
    w.write(0, _frames(2, a=8))
    store = w.commit()
    assert store.frames(slice(None), 8).shape == (2, 8, 100)
    with pytest.raises(StoreError, match="not the 16-antenna subset"):
        store.frames(slice(None), 16)
