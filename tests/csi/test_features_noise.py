import numpy as np
import pytest

from csi.features import convert_layout, feature_names, from_features, n_features, to_features
from csi.noise import PolarNoise, noise_fraction


def _csi(shape=(3, 8, 100)):
    rng = np.random.default_rng(0)
    return (rng.normal(size=shape) + 1j * rng.normal(size=shape)).astype(np.complex64)


def test_polar_features_follow_the_paper_column_order():
    h = _csi()
    f = to_features(h)
    assert f.shape == (3, n_features(8)) and f.dtype == np.float32
    names = feature_names(8)
    assert names[:4] == ["A1S1Mod", "A1S1Arg", "A1S2Mod", "A1S2Arg"]
    assert names[-1] == "A8S100Arg"
    col = names.index("A3S17Arg")
    assert f[1, col] == pytest.approx(np.angle(h[1, 2, 16]), abs=1e-6)
    col = names.index("A8S100Mod")
    assert f[2, col] == pytest.approx(abs(h[2, 7, 99]), rel=1e-6)


@pytest.mark.parametrize("layout", ["polar", "cartesian"])
def test_round_trip(layout):
    h = _csi()
    np.testing.assert_allclose(from_features(to_features(h, layout), layout), h, atol=1e-5)


def test_layout_conversion_and_errors():
    h = _csi()
    cart = convert_layout(to_features(h, "polar"), "polar", "cartesian")
    np.testing.assert_allclose(cart, to_features(h, "cartesian"), atol=1e-5)
    assert feature_names(1, "cartesian")[:2] == ["A1S1Re", "A1S1Im"]
    with pytest.raises(ValueError, match="layout"):
        to_features(h, "spherical")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="shape"):
        to_features(np.zeros((3, 8, 99), complex))
    with pytest.raises(ValueError, match="multiple of 200"):
        from_features(np.zeros((2, 150)))


def test_noise_levels_and_ranges():
    f = to_features(_csi((400, 8, 100)))
    noise = PolarNoise.fit(f, "high")
    lo, hi = noise.modulus_range
    noisy = noise(f, np.random.default_rng(1))
    assert noisy.shape == f.shape and noisy.dtype == np.float32
    mod, arg = noisy[:, 0::2], noisy[:, 1::2]
    assert mod.min() >= lo and mod.max() <= hi
    assert arg.min() >= -np.pi and arg.max() <= np.pi
    # 30 % of the modulus range (before clipping pulls the tails in).
    spread = np.std(mod - f[:, 0::2])
    assert 0.2 * (hi - lo) < spread < 0.3 * (hi - lo)
    np.testing.assert_array_equal(PolarNoise.fit(f, "none")(f, np.random.default_rng(1)), f)
    a = noise(f, np.random.default_rng(7))
    np.testing.assert_array_equal(a, noise(f, np.random.default_rng(7)))  # seeded
    # the same noise from draws a caller brings: one per modulus, then one per argument
    rng = np.random.default_rng(7)
    shape = noise.draws_shape(f.shape)
    assert shape == (400, 800)
    np.testing.assert_array_equal(
        a, noise.perturb(f, rng.standard_normal(shape), rng.standard_normal(shape))
    )


def test_noise_level_names():
    assert [noise_fraction(x) for x in ("none", "low", "medium", "high")] == [0, 0.1, 0.2, 0.3]
    with pytest.raises(ValueError, match="unknown noise level"):
        noise_fraction("extreme")
    with pytest.raises(ValueError, match="in \\[0, 1\\]"):
        noise_fraction(1.5)


def test_arguments_lie_in_the_half_open_range():
    # -0.0 imaginary parts (frequent after 1/256 quantisation) must not give -pi.
    cells = np.array([complex(-0.5, -0.0), complex(-0.5, 0.0), complex(0.25, -0.0), 0.5j])
    h = np.tile(cells, 25).astype(np.complex64).reshape(1, 1, 100)
    assert np.signbit(h.imag[0, 0, 0])  # the cast kept the negative zero
    arg = to_features(h)[0, 1::2]
    assert arg.min() > -np.pi and arg.max() <= np.float32(np.pi)
    np.testing.assert_array_equal(arg[:4], np.float32([np.pi, np.pi, 0.0, np.pi / 2]))
    # Polar features from elsewhere (a client's own np.angle) are brought to the same values.
    theirs = np.stack([np.abs(h), np.angle(h)], axis=-1).reshape(1, -1)
    assert theirs[0, 1] == np.float32(-np.pi)
    np.testing.assert_array_equal(convert_layout(theirs, "polar", "polar"), to_features(h))
