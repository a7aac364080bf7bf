"""ONNX Runtime models and the micro-batcher, without HTTP."""

from __future__ import annotations

import asyncio
from pathlib import Path

import numpy as np
import pytest

from csi.bundle import BundleError
from service.inference import MicroBatcher, Model, discover_bundles
from tests.service.conftest import in_process
from tests.service.frames import csi_json, frames_at


@pytest.fixture(scope="module")
def model(models_dir: Path) -> Model:
    return Model.load(models_dir / "ula-16-knn", threads=1)


def test_discover_bundles(models_dir: Path, tmp_path: Path) -> None:
    names = [p.name for p in discover_bundles(models_dir)]
    assert names == ["ula-16-knn", "ula-8", "ula-8-knn"]
    assert discover_bundles(models_dir / "ula-8") == [models_dir / "ula-8"]
    with pytest.raises(BundleError, match="does not exist"):
        discover_bundles(tmp_path / "none")


def test_int8_variant_loads_and_agrees_with_fp32(models_dir: Path) -> None:
    fp32 = Model.load(models_dir / "ula-8", "fp32", threads=1)
    int8 = Model.load(models_dir / "ula-8", "int8", threads=1)
    x = np.random.default_rng(0).normal(0, 1, (4, fp32.manifest.n_features)).astype(np.float32)
    x[:, 1::2] = np.clip(x[:, 1::2], -np.pi, np.pi)
    assert int8.variant == "int8"
    assert np.abs(fp32.run(x) - int8.run(x)).max() < 200.0  # mm, dynamic quantisation


def test_micro_batcher_batches_concurrent_requests_and_keeps_their_order(model: Model) -> None:
    rng = np.random.default_rng(1)
    x = rng.normal(0, 1, (40, model.manifest.n_features)).astype(np.float32)
    expected = model.run(x)
    sizes: list[int] = []

    async def go(enabled: bool) -> np.ndarray:
        b = MicroBatcher(
            model,
            max_batch=16,
            max_wait_s=0.02,
            enabled=enabled,
            observer=lambda _m, n, _s: sizes.append(n),
        )
        b.start()
        try:
            out = await asyncio.gather(*(b.predict(x[i : i + 1]) for i in range(40)))
        finally:
            await b.stop()
        return np.concatenate(out)

    batched = asyncio.run(go(True))
    assert np.allclose(batched, expected, atol=1e-2)
    assert sum(sizes) == 40 and max(sizes) == 16 and len(sizes) <= 4
    sizes.clear()
    alone = asyncio.run(go(False))
    assert np.allclose(alone, expected, atol=1e-2) and sizes == [1] * 40


def test_micro_batcher_reports_model_failures_to_every_waiter(model: Model) -> None:
    async def go() -> list[BaseException | np.ndarray]:
        b = MicroBatcher(model, max_batch=8, max_wait_s=0.01)
        b.start()
        bad = np.zeros((1, 7), dtype=np.float32)  # wrong width: ORT refuses
        try:
            return await asyncio.gather(*(b.predict(bad) for _ in range(3)), return_exceptions=True)
        finally:
            await b.stop()

    results = asyncio.run(go())
    assert all(isinstance(r, Exception) for r in results)


def test_lone_request_does_not_wait_for_companions_that_cannot_come(model: Model) -> None:
    x = np.zeros((1, model.manifest.n_features), dtype=np.float32)
    sizes: list[int] = []

    async def go() -> None:
        in_flight = 1  # only this request is being served
        b = MicroBatcher(
            model,
            max_batch=32,
            max_wait_s=60.0,  # without the hint a lone request would sit here for a minute
            observer=lambda _m, n, _s: sizes.append(n),
            in_flight=lambda: in_flight,
        )
        b.start()
        try:
            await asyncio.wait_for(b.predict(x), timeout=20.0)
            in_flight = 3  # now three are in flight: the batch waits for the other two
            out = await asyncio.wait_for(
                asyncio.gather(*(b.predict(x) for _ in range(3))), timeout=20.0
            )
            assert len(out) == 3
        finally:
            await b.stop()

    asyncio.run(go())
    assert sizes == [1, 3]


def test_a_bundle_with_uncertainty_gives_each_position_its_std(models_dir: Path) -> None:
    hynn = Model.load(models_dir / "ula-8", threads=1)  # trained here: has position_std_mm
    knn = Model.load(models_dir / "ula-16-knn", threads=1)  # an older contract: position only
    assert hynn.manifest.uncertainty_output == "position_std_mm"
    assert hynn.manifest.correlation_output == "position_corr"
    assert knn.manifest.uncertainty_output is None and knn.manifest.correlation_output is None
    out = hynn.run(np.zeros((3, hynn.manifest.n_features), dtype=np.float32))
    # x, y, then 1-sigma per axis, then the correlation of the two errors
    assert out.shape == (3, 5) and (out[:, 2:4] > 0).all() and (np.abs(out[:, 4]) < 1).all()
    assert knn.run(np.zeros((3, knn.manifest.n_features), dtype=np.float32)).shape == (3, 2)


def test_locate_answers_carry_the_bundles_std_and_the_filter_uses_it(models_dir: Path) -> None:
    h = frames_at(np.array([[-800.0, 1800.0]]), 8)[0]

    async def run() -> tuple[dict, dict, dict]:
        async with in_process(models_dir) as (_, client):
            sid = (await client.post("/sessions", json={"model": "ula-8"})).json()["session_id"]
            body = {"session_id": sid, "timestamp": 0.0, "csi": csi_json(h)}
            with_std = (await client.post("/locate", json=body)).json()
            knn = {
                "model": "ula-16-knn",
                "csi": csi_json(frames_at(np.array([[-800.0, 1800.0]]), 16)[0]),
            }
            without = (await client.post("/locate", json=knn)).json()
            return with_std, without, (await client.get(f"/sessions/{sid}")).json()

    with_std, without, session = asyncio.run(run())
    std, corr = with_std["raw_std"], with_std["raw_corr"]
    assert std["x"] > 0 and std["y"] > 0 and without["raw_std"] is None
    assert -1 < corr < 1 and without["raw_corr"] is None
    # The session started at this fix with the fix's own R: its position covariance is R.
    cxy = corr * std["x"] * std["y"]
    expected = [[std["x"] ** 2, cxy], [cxy, std["y"] ** 2]]
    np.testing.assert_allclose(session["covariance"], expected, rtol=1e-6, atol=1e-12)
