"""ONNX Runtime models and the micro-batcher, without HTTP."""

from __future__ import annotations

import asyncio
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import cast

import httpx
import numpy as np
import pytest

from csi.bundle import BundleError
from service.inference.batcher import MicroBatcher
from service.inference.model import Model, discover_bundles
from service.quotas import Refused
from service.settings import Spinning
from tests.conftest import eventually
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


@pytest.mark.parametrize(
    ("spinning", "allow", "stop"),
    [("during-runs", "1", "1"), ("always", "1", None), ("never", "0", None)],
)
def test_spinning_setting_reaches_onnx_runtime(
    models_dir: Path, spinning: Spinning, allow: str, stop: str | None
) -> None:
    """'during-runs' spins inside a run only: ONNX Runtime stops the threads when it returns."""
    model = Model.load(models_dir / "ula-16-knn", threads=2, spinning=spinning)
    got = model.session.get_session_options()
    assert got.get_session_config_entry("session.intra_op.allow_spinning") == allow
    if stop is None:
        with pytest.raises(RuntimeError, match="does not have configuration"):
            got.get_session_config_entry("session.force_spinning_stop")
    else:
        assert got.get_session_config_entry("session.force_spinning_stop") == stop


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


class SlowModel:
    """A ``Model`` for the batcher alone: each run sleeps, then answers every frame's first two
    features, so a result shows whose frame it was; ``log`` records each refusal and each run's
    end in the order they happened."""

    def __init__(self, run_s: float) -> None:
        self.model_id = "slow"
        self.run_s = run_s
        self.executor = ThreadPoolExecutor(max_workers=1)
        self.log: list[str] = []

    def run(self, features: np.ndarray) -> np.ndarray:
        time.sleep(self.run_s)
        self.log.append(f"ran {features.shape[0]}")
        return features[:, :2].copy()


def _frames(n: int) -> list[np.ndarray]:
    return [np.full((1, 4), float(i), dtype=np.float32) for i in range(n)]


async def _flood(b: MicroBatcher, frames: list[np.ndarray], log: list[str]) -> list[object]:
    """Every frame at once (``b`` started); a refusal is logged the moment its caller hears it."""

    async def one(x: np.ndarray) -> object:
        try:
            return await b.predict(x)
        except Refused as exc:
            log.append("refused")
            return exc

    return await asyncio.wait_for(asyncio.gather(*(one(x) for x in frames)), timeout=30.0)


async def _flood_then(
    b: MicroBatcher, frames: list[np.ndarray], log: list[str], then: np.ndarray | None = None
) -> tuple[list[object], np.ndarray | None]:
    """The flood, then (when given) one more frame once it is over."""
    b.start()
    try:
        results = await _flood(b, frames, log)
        later = None if then is None else await asyncio.wait_for(b.predict(then), timeout=30.0)
        return results, later
    finally:
        await b.stop()


@pytest.mark.parametrize("enabled", [True, False])
def test_a_flood_beyond_the_bound_is_refused_at_once_and_the_rest_served(enabled: bool) -> None:
    slow = SlowModel(run_s=0.2)
    b = MicroBatcher(
        cast(Model, slow), max_batch=4, max_wait_s=0.0, enabled=enabled,
        max_queued_frames=6, deadline_s=60.0,
    )  # fmt: skip
    frames = _frames(20)
    results, _ = asyncio.run(_flood_then(b, frames, slow.log))
    served = [i for i, r in enumerate(results) if isinstance(r, np.ndarray)]
    refused = [r for r in results if isinstance(r, Refused)]
    assert served == list(range(6)) and len(refused) == 14  # the first six fill the bound
    for i in served:
        np.testing.assert_array_equal(results[i], frames[i][:, :2])
    for r in refused:
        assert (r.status, r.reason, r.retry_after) == (503, "overloaded", "1")
        assert "6 frames waiting" in str(r)
    # Every refusal came before the first run ended: nobody waited for the queue to drain.
    assert slow.log[:14] == ["refused"] * 14 and slow.log[14:] == (
        ["ran 4", "ran 2"] if enabled else ["ran 1"] * 6
    )
    assert b.pending == 0


@pytest.mark.parametrize("enabled", [True, False])
def test_frames_that_waited_past_their_deadline_are_refused_not_run(enabled: bool) -> None:
    slow = SlowModel(run_s=0.3)  # the first run alone outlasts the others' deadline
    b = MicroBatcher(
        cast(Model, slow), max_batch=2, max_wait_s=0.0, enabled=enabled,
        max_queued_frames=100, deadline_s=0.1,
    )  # fmt: skip
    frames = _frames(6)
    results, later = asyncio.run(_flood_then(b, frames, slow.log, then=frames[5]))
    first = 2 if enabled else 1  # the first batch (or, unbatched, the first frame) ran in time
    for i in range(first):
        np.testing.assert_array_equal(cast(np.ndarray, results[i]), frames[i][:, :2])
    late = results[first:]
    assert all(isinstance(r, Refused) and r.status == 503 for r in late)
    assert "waited" in str(late[0]) and "(at most 100 ms)" in str(late[0])
    assert slow.log.count("refused") == 6 - first  # the late frames never ran
    assert [e for e in slow.log if e.startswith("ran")] == [f"ran {first}", "ran 1"]
    # the queue is empty again: a new frame is served
    np.testing.assert_array_equal(cast(np.ndarray, later), frames[5][:, :2])
    assert b.pending == 0


def test_a_request_larger_than_the_bound_runs_when_nothing_waits() -> None:
    slow = SlowModel(run_s=0.0)
    b = MicroBatcher(cast(Model, slow), max_batch=4, max_queued_frames=8, deadline_s=60.0)
    x = np.ones((12, 4), dtype=np.float32)
    _, out = asyncio.run(_flood_then(b, [], slow.log, then=x))
    assert cast(np.ndarray, out).shape == (12, 2)


def test_a_flood_of_locate_gets_503_with_retry_after_and_healthz_stays_fast(
    models_dir: Path,
) -> None:
    """A slow model behind a small bound: the flood is shed with 503 + Retry-After (never a 500),
    /healthz answers while the model is still busy, and afterwards frames are served again."""
    h = frames_at(np.array([[-800.0, 1800.0]]), 8)[0]
    body = {"model": "ula-8-knn", "csi": csi_json(h)}

    async def run() -> tuple[list[httpx.Response], httpx.Response, list[str], str, int]:
        async with in_process(models_dir, max_queued_frames=4, queue_deadline_ms=60_000) as (
            app,
            client,
        ):
            served = app.state.hynn.models.find("ula-8-knn")
            model = served.model
            log: list[str] = []
            real_run = model.run

            def slow_run(features: np.ndarray) -> np.ndarray:
                time.sleep(1.5)
                log.append("ran")
                return real_run(features)

            model.run = slow_run
            flood = asyncio.gather(*(client.post("/locate", json=body) for _ in range(40)))
            batcher = served.batcher
            await asyncio.to_thread(
                eventually, lambda: batcher.pending >= 4, timeout_s=30.0, what="a full bound"
            )
            health = await client.get("/healthz")
            log.append("healthz")
            responses = await asyncio.wait_for(flood, timeout=60.0)
            model.run = real_run
            after = await client.post("/locate", json=body)
            metrics = (await client.get("/metrics")).text
            return responses, health, log, metrics, after.status_code

    responses, health, log, metrics, after = asyncio.run(run())
    codes = [r.status_code for r in responses]
    assert set(codes) == {200, 503} and codes.count(200) >= 4, codes
    for r in responses:
        if r.status_code == 503:
            assert r.headers["Retry-After"] == "1" and "frames waiting" in r.json()["detail"]
    assert health.status_code == 200 and log[0] == "healthz"  # before the first slow run ended
    assert f'hynn_refusals_total{{reason="overloaded"}} {codes.count(503)}.0' in metrics
    assert after == 200
