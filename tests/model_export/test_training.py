"""Training: resuming an interrupted run, noise augmentation, the grid network's bundle."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from csi.bundle import UNCERTAINTY_OUTPUT_NAME
from csi.features import convert_layout
from csi.geometry import grid_positions_mm
from csi.noise import PolarNoise
from csi.store import CsiStore
from model_export.bundle.export import export_onnx, ort_predict, ort_session, verify_bundle
from model_export.defaults import PROFILE_NAMES
from model_export.evaluate.evaluation import model_inputs
from model_export.nets.gridnet import GRID_PROFILES, GridNet, GridProfile, RowDropout
from model_export.nets.hynn import PROFILES
from model_export.nets.profiles import get_profile
from model_export.pipeline import reexport_bundle, train_bundle
from model_export.train.augment import POOL_BATCHES, DrawPool, NoiseAugmenter, modulus_range
from model_export.train.build import build_model
from model_export.train.config import TrainConfig
from model_export.train.loop import EuclideanLoss, fit
from model_export.train.prepare import Prepared, prepare


@pytest.fixture(scope="module")
def prep(tiny_store: CsiStore) -> Prepared:
    return prepare(tiny_store, 8, split="spatial")


def test_every_profile_name_builds_and_the_names_index_both_registries() -> None:
    for name in PROFILE_NAMES:
        assert get_profile(name).name == name
    # PROFILE_NAMES is the torch-free index the command line offers: exactly the two registries
    assert not set(GRID_PROFILES) & set(PROFILES)
    assert sorted(PROFILE_NAMES) == sorted({*GRID_PROFILES, *PROFILES})


def test_the_angle_taps_image_needs_delay_taps() -> None:
    profile = replace(GRID_PROFILES["angle-taps"], delay_half_width=None)
    with pytest.raises(ValueError, match="needs delay taps"):
        GridNet(8, profile)


@pytest.mark.parametrize(("antennas", "rate"), [(8, 0.0), (16, 0.0), (32, 0.1), (64, 0.1)])
def test_grid_dropout_follows_the_antenna_count(antennas: int, rate: float) -> None:
    net = GridNet(antennas, GRID_PROFILES["grid"])
    rates = {m.p for m in net.modules() if isinstance(m, torch.nn.Dropout)}
    assert rates == {rate}
    assert GridProfile("x", dropout=((16, 0.2),)).dropout_at(8) == 0.2  # below the first entry


def test_row_dropout_drops_whole_rows_in_training_only() -> None:
    layer = RowDropout(0.25)
    x = torch.rand(4000, 16) + 1.0
    torch.manual_seed(0)
    y = layer.train()(x)
    dropped = (y == 0).all(dim=1)
    kept = ~dropped
    assert ((y == 0) == dropped[:, None]).all()  # a row goes whole or not at all
    assert abs(float(dropped.float().mean()) - 0.25) < 0.03
    torch.testing.assert_close(y[kept], x[kept] / 0.75)  # kept rows keep the expectation
    assert torch.equal(layer.eval()(x), x)
    with pytest.raises(ValueError, match="row dropout"):
        RowDropout(1.0)


def test_only_the_hybrid_drops_image_rows_by_the_antenna_count() -> None:
    profile = replace(GRID_PROFILES["angle-taps"], branch_dropout=((8, 0.3), (32, 0.1)))
    for antennas, rate in ((8, 0.3), (16, 0.3), (32, 0.1), (64, 0.1)):
        net = GridNet(antennas, profile)
        assert [m.p for m in net.modules() if isinstance(m, RowDropout)] == [rate]
    for branches in ("mlp", "cnn"):
        net = GridNet(8, profile, branches)
        assert not any(isinstance(m, RowDropout) for m in net.modules())


class Interrupt(Exception):
    pass


def _train(
    prep: Prepared, state: Path | None, stop_after: int | None, augment: bool = True
) -> dict[str, torch.Tensor]:
    calls = {"n": 0}

    class Identity:  # an augmenter that changes nothing and counts its batches
        def __call__(self, x: np.ndarray, rng: np.random.Generator) -> np.ndarray:
            calls["n"] += 1
            if stop_after is not None and calls["n"] > stop_after:
                raise Interrupt
            return x

        def for_epoch(self, rng: np.random.Generator, batch_shape: tuple[int, int]) -> Identity:
            return self

    torch.manual_seed(0)
    model = build_model(prep, "grid-tiny")
    config = TrainConfig(epochs=3, batch_size=256, progress=False, threads=1).for_antennas(
        prep.n_antennas
    )
    span = prep.target_span_mm
    split = prep.split
    fit(model, prep.x, prep.y, split.train, split.val, span, config,
        augment=Identity() if augment else None, state_path=state)  # fmt: skip
    return model.state_dict()


def test_rows_transformed_once_train_as_rows_transformed_every_step(prep: Prepared) -> None:
    # without augmentation the training rows' frame normalisation and delay taps are cached;
    # an augmenter (here one that changes nothing) makes every step compute them again
    cached, per_step = _train(prep, None, None, augment=False), _train(prep, None, None)
    for key, value in per_step.items():
        torch.testing.assert_close(cached[key], value)


def test_an_interrupted_run_resumes_to_the_same_weights(prep: Prepared, tmp_path: Path) -> None:
    whole = _train(prep, None, None)
    state = tmp_path / "state.pt"
    steps_per_epoch = len(prep.split.train) // 256
    with pytest.raises(Interrupt):
        _train(prep, state, stop_after=steps_per_epoch + 3)  # dies inside epoch 2
    assert state.is_file() and torch.load(state, weights_only=False)["epoch"] == 1
    resumed = _train(prep, state, None)
    for key, value in whole.items():
        torch.testing.assert_close(resumed[key], value)


def test_epochs_patience_and_weight_decay_follow_the_antenna_count_unless_given() -> None:
    by_count = {n: TrainConfig().for_antennas(n) for n in (8, 16, 32, 64)}
    assert {n: c.epochs for n, c in by_count.items()} == {8: 150, 16: 90, 32: 60, 64: 90}
    assert {n: c.decay for n, c in by_count.items()} == {8: 1e-2, 16: 1e-2, 32: 1e-2, 64: 1e-1}
    assert TrainConfig(weight_decay=0.0).for_antennas(64).decay == 0.0
    assert by_count[8].stop_patience == 37 and by_count[64].stop_patience == 22
    assert TrainConfig(epochs=20).for_antennas(8).stop_patience == 10
    assert TrainConfig(epochs=20, patience=3).for_antennas(64).epochs == 20
    with pytest.raises(ValueError, match="antenna count"):
        _ = TrainConfig().stop_patience
    with pytest.raises(ValueError, match="antenna count"):
        _ = TrainConfig().decay


def test_the_euclidean_loss_is_the_mean_error_in_mm_over_the_mean_span() -> None:
    span = np.array([1200.0, 2400.0])
    rng = np.random.default_rng(0)
    target = rng.uniform(size=(50, 2))
    scaled = target + rng.normal(scale=0.02, size=(50, 2))
    mm = np.linalg.norm((scaled - target) * span, axis=1).mean()
    loss = EuclideanLoss(span)(torch.from_numpy(scaled).float(), torch.from_numpy(target).float())
    assert float(loss) * span.mean() == pytest.approx(mm, rel=1e-5)
    with pytest.raises(ValueError, match="unknown loss"):
        TrainConfig(loss="huber")


def test_augmenter_adds_the_papers_noise_only_where_asked(prep: Prepared) -> None:
    rows = prep.split.train[:64]
    span = modulus_range(prep.x, prep.layout, prep.split.train)
    rng = np.random.default_rng(0)
    clean = NoiseAugmenter(prep.layout, span, ("none",))(prep.x[rows], rng)
    np.testing.assert_array_equal(clean, prep.x[rows])
    noisy = NoiseAugmenter(prep.layout, span, ("high",))(prep.x[rows], rng)
    moduli = noisy[:, 0::2]
    assert np.abs(noisy - prep.x[rows]).mean() > 0.1
    assert moduli.min() >= span[0] - 1e-6 and moduli.max() <= span[1] + 1e-6
    with pytest.raises(ValueError, match="noise levels"):
        NoiseAugmenter(prep.layout, span, ("loud",))


@pytest.mark.parametrize("pooled", [False, True], ids=["fresh", "epoch-pool"])
def test_augmenter_draws_the_papers_noise_and_repeats_it(prep: Prepared, pooled: bool) -> None:
    """Its draws come from torch's generator, fresh or from an epoch's pool: the same spread as
    ``PolarNoise`` itself gives at each level, and the same rows again from the same seed."""
    rows = prep.split.train[:256]
    span = modulus_range(prep.x, prep.layout, prep.split.train)
    polar = convert_layout(prep.x[rows], prep.layout, "polar")
    for level in ("low", "high"):
        augment = NoiseAugmenter(prep.layout, span, (level,))
        if pooled:
            augment = augment.for_epoch(np.random.default_rng(7), (len(rows), prep.x.shape[1]))
        noisy = augment(prep.x[rows], np.random.default_rng(3))
        ours = convert_layout(noisy, prep.layout, "polar")
        paper = PolarNoise(span, level)(polar, np.random.default_rng(3))
        for part in (0, 1):  # modulus, argument (its change taken on the circle: the layout's
            # round trip may land a clipped +pi at -pi)
            ours_d, paper_d = (
                ours[:, part::2] - polar[:, part::2],
                paper[:, part::2] - polar[:, part::2],
            )
            if part:
                ours_d, paper_d = np.angle(np.exp(1j * ours_d)), np.angle(np.exp(1j * paper_d))
            assert np.std(ours_d) == pytest.approx(np.std(paper_d), rel=0.02)
        np.testing.assert_array_equal(noisy, augment(prep.x[rows], np.random.default_rng(3)))


def test_an_epochs_batches_read_stretches_of_one_pool(prep: Prepared) -> None:
    pool = DrawPool(np.arange(1000, dtype=np.float32))
    first, second = (pool.take((2, 3, 5), np.random.default_rng(seed)) for seed in (0, 1))
    for taken in (first, second):  # a contiguous stretch of the pool, shaped
        assert taken.shape == (2, 3, 5)
        np.testing.assert_array_equal(taken.ravel(), np.arange(30) + taken.flat[0])
    assert first.flat[0] != second.flat[0]  # at an offset of each batch's own
    fresh = pool.take((40, 30), np.random.default_rng(0))  # more than it holds: fresh draws
    assert fresh.shape == (40, 30) and abs(float(fresh.mean())) < 0.1
    span = modulus_range(prep.x, prep.layout, prep.split.train)
    batch = (64, prep.x.shape[1])
    epoch = NoiseAugmenter(prep.layout, span, ("low",)).for_epoch(np.random.default_rng(0), batch)
    assert epoch.pool is not None
    assert epoch.pool.values.shape == (POOL_BATCHES * 2 * 64 * prep.x.shape[1] // 2,)
    rows = prep.split.train[:64]
    a, b = (epoch(prep.x[rows], np.random.default_rng(seed)) for seed in (0, 1))
    assert np.abs(a - b).mean() > 0.01  # the same rows, other noise


@pytest.mark.slow  # trains, or synthesises a store
def test_grid_bundle_exports_position_and_std(tiny_store: CsiStore, tmp_path: Path) -> None:
    bundle = train_bundle(
        tiny_store, 8, tmp_path, profile="grid-tiny", epochs=2, progress=False,
        augment=("none", "high"), threads=1,
    )  # fmt: skip
    m = verify_bundle(bundle)
    assert m.uncertainty_output == UNCERTAINTY_OUTPUT_NAME
    assert m.training["augment"] == ["none", "high"] and m.training["epochs_run"] == 2
    assert not (bundle / "training-state.pt").exists()  # removed once the bundle is written
    cover = m.test_metrics["uncertainty"]
    assert 0.0 < cover["within_1_sigma"] < cover["within_2_sigma"] <= 1.0
    out = reexport_bundle(bundle, tmp_path / "re")
    assert verify_bundle(out).training["reexport"]["parity_max_diff_mm"] <= 0.1


def test_knn_gets_the_grid_models_inputs(prep: Prepared) -> None:
    """The baseline reads the frame-normalised delay taps the dense branch reads, centred per
    element and scaled as one (taps far from the line of sight keep their low energy)."""
    model = build_model(prep, "grid-tiny", "mlp")
    z = model_inputs(model, prep.x[prep.split.train[:2000]])
    assert z.shape == (2000, 8 * 5 * 2)  # 8 antennas, taps -2..2, real and imaginary
    assert abs(float(z.mean())) < 0.05 and abs(float(np.sqrt((z**2).mean())) - 1.0) < 0.05
    per_tap = np.sqrt((z.reshape(2000, 8, 5, 2) ** 2).mean(axis=(0, 1, 3)))
    assert per_tap[2] > 1.5 * per_tap[[0, 4]].max()  # tap 0, the line of sight, holds the most


@pytest.mark.parametrize("profile", ["grid", "grid-delay", "angle-taps"])
def test_grid_networks_export_to_onnx_with_parity(
    prep: Prepared, profile: str, tmp_path: Path
) -> None:
    model = build_model(prep, profile)
    path = export_onnx(model, prep.x.shape[1], tmp_path / "m.onnx")
    rows = prep.x[prep.split.test[:64]]
    with torch.no_grad():
        expected = model(torch.from_numpy(np.ascontiguousarray(rows)))[0].numpy()
    np.testing.assert_allclose(ort_predict(ort_session(path), rows), expected, atol=1e-2)


def test_int8_quantises_learned_weights_and_keeps_the_dfts_exact(
    prep: Prepared, tmp_path: Path
) -> None:
    import onnx

    from model_export.bundle.export import quantise_int8

    model = build_model(prep, "angle-taps")
    fp32 = export_onnx(model, prep.x.shape[1], tmp_path / "m.onnx")
    int8 = onnx.load(str(quantise_int8(fp32, tmp_path / "m.int8.onnx"))).graph
    dfts = {"delay_taps", "angle_taps"}
    kept = {n.name.split("/")[-2] for n in int8.node if n.op_type == "MatMul"}
    quantised = {n.name for n in int8.node if n.op_type == "MatMulInteger"}
    assert dfts <= kept
    assert quantised and not any(d in name for name in quantised for d in dfts)


@pytest.mark.slow  # synthesises stores and trains
def test_a_store_with_people_trains_on_both_and_reports_the_blocked_rows_apart(
    tmp_path: Path,
) -> None:
    """A store with blocked rows: the network trains on the training positions' clear and
    blocked frames, validation stays on the clear rows of the clear store's split, and the
    manifest reports the blocked test rows apart."""
    from csi.synthesis import synthesise_store

    positions = grid_positions_mm(100.0)
    clear = synthesise_store(tmp_path / "clear", positions_mm=positions)
    people = synthesise_store(tmp_path / "people", positions_mm=positions, blockage_share=0.5)
    kw = {"profile": "tiny", "epochs": 2, "progress": False, "int8": False, "threads": 1}
    a = verify_bundle(train_bundle(clear, 8, tmp_path / "a", **kw))  # type: ignore[arg-type]
    b = verify_bundle(train_bundle(people, 8, tmp_path / "b", **kw))  # type: ignore[arg-type]
    split = b.training["split"]
    assert split["train"] == a.training["split"]["train"] + split["train_blocked"]
    assert split["val"] == a.training["split"]["val"] and split["test_blocked"] > 0
    blocked = b.test_metrics["blocked"]
    assert blocked["n"] == split["test_blocked"]
    assert set(blocked["noise"]) == set(b.test_metrics["noise"])
    assert 0.0 < blocked["uncertainty"]["within_2_sigma"] <= 1.0
