import numpy as np
import pytest

from csi.geometry import (
    ANTENNA_SUBSETS,
    DATASET_N_POSITIONS,
    antenna_indices,
    array_geometry,
    grid_positions_mm,
    in_squares,
    subcarrier_frequencies_hz,
)


@pytest.mark.parametrize("name", ["ULA", "URA", "DIS"])
def test_positions_match_the_real_antenna_files(real_data, name):
    real = np.load(real_data / f"{name}_lab_LoS" / "antenna_positions.npy")
    np.testing.assert_allclose(array_geometry(name).positions_mm, real, atol=1e-6)


def test_ula_facts():
    pos = array_geometry("ULA").positions_mm
    assert pos[0, 0] == 2205 and pos[-1, 0] == -2205
    np.testing.assert_allclose(np.diff(pos[:, 0]), -70.0)
    assert (pos[:, 1] == 0).all() and (pos[:, 2] == 1000).all()


def test_normals_are_unit_and_face_the_users():
    for name in ("ULA", "URA", "DIS"):
        g = array_geometry(name)
        np.testing.assert_allclose(np.linalg.norm(g.normals, axis=1), 1.0)
        towards_centre = np.array([0.0, 2562.0, 1000.0]) - g.positions_mm
        assert (np.sum(towards_centre * g.normals, axis=1) > 0).all()


def test_paper_subsets():
    assert antenna_indices("ULA", 8) == tuple(range(28, 36))
    assert antenna_indices("ULA", 32) == tuple(range(16, 48))
    for array, subsets in ANTENNA_SUBSETS.items():
        for n, idx in subsets.items():
            assert len(idx) == n == len(set(idx)), (array, n)
            assert all(0 <= i < 64 for i in idx)
    with pytest.raises(ValueError, match="no ULA subset of 12"):
        antenna_indices("ULA", 12)


def test_grid_reproduces_the_dataset_size():
    grid = grid_positions_mm(5.0)
    assert len(grid) == DATASET_N_POSITIONS
    assert in_squares(grid).all()
    assert not in_squares(np.array([[0.0, 2000.0], [-800.0, 2600.0]])).any()


def test_subcarriers():
    f = subcarrier_frequencies_hz()
    assert len(f) == 100
    np.testing.assert_allclose(np.diff(f), 200e3)
    assert f.mean() == pytest.approx(2.61e9)
