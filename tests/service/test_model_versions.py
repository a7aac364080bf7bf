"""Model versions: the registry's aliases, pins and retirement, and ``POST /admin/models/reload``
on an app in this process (k-NN bundles: nothing trained here)."""

from __future__ import annotations

import asyncio
import contextlib
import json
import shutil
from collections.abc import AsyncIterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, cast

import httpx
import numpy as np
import onnx
import pytest

from csi.bundle import BundleError, BundleManifest
from csi.store import CsiStore
from service.inference.batcher import MicroBatcher
from service.inference.model import Model, bundle_version
from service.inference.registry import ModelRegistry, RetiredVersion, Served, UnknownModel
from service.store.memory import MemorySessionStore
from service.store.records import SessionRecord
from tests.service.bundles import knn_graph, replace_bundle, write_knn_bundle
from tests.service.conftest import in_process
from tests.service.frames import features_bytes, frames_at

KNN = "ula-8-knn"
ADMIN = {"X-API-Key": "secret"}


@dataclass
class _FakeModel:
    model_id: str
    version: str

    @property
    def name(self) -> str:
        return f"{self.model_id}@{self.version}"


def _served(model_id: str, version: str) -> Served:
    return Served(cast(Model, _FakeModel(model_id, version)), cast(MicroBatcher, None))


def test_an_id_names_the_current_version_and_id_at_version_that_version() -> None:
    registry = ModelRegistry(keep=2)
    v1, v2, other = _served("ula-8", "v1"), _served("ula-8", "v2"), _served("ula-16", "a")
    assert registry.install(v1) == [] and registry.install(other) == []
    assert registry.find("ula-8") is v1
    assert registry.install(v2) == []
    assert registry.find("ula-8") is v2 and registry.find("ula-8@v1") is v1
    assert registry.find("ula-8@v2") is v2 and registry.is_current(v2)
    assert not registry.is_current(v1)
    assert [s.name for s in registry.current()] == ["ula-16@a", "ula-8@v2"]
    assert [s.name for s in registry.loaded()] == ["ula-16@a", "ula-8@v1", "ula-8@v2"]
    assert registry.ids() == ["ula-16", "ula-8"]


def test_an_unknown_model_or_version_says_what_is_loaded() -> None:
    registry = ModelRegistry()
    registry.install(_served("ula-8", "v1"))
    with pytest.raises(UnknownModel, match=r"unknown version 'ula-8@v9'; loaded: \['ula-8@v1'\]"):
        registry.find("ula-8@v9")
    with pytest.raises(UnknownModel, match="unknown model 'ula-64'"):
        registry.find("ula-64")


def test_the_oldest_version_beyond_keep_retires_and_its_sessions_hear_it() -> None:
    registry = ModelRegistry(keep=2)
    v1, v2, v3 = (_served("ula-8", v) for v in ("v1", "v2", "v3"))
    registry.install(v1)
    registry.install(v2)
    assert registry.install(v3) == [v1]
    assert registry.pinned("ula-8", "v2") is v2
    assert registry.pinned("ula-8", None) is v3  # a record from before versions
    with pytest.raises(RetiredVersion) as retired:
        registry.pinned("ula-8", "v1")
    assert retired.value.current == "ula-8@v3" and "not served any more" in str(retired.value)
    # A rollback makes v2 current again; the next version then retires v3, the least recent.
    assert registry.point("ula-8", "v2") is v2 and registry.find("ula-8") is v2
    assert registry.install(_served("ula-8", "v4")) == [v3]


def test_a_spare_serves_by_name_without_being_current_until_installed() -> None:
    registry = ModelRegistry(keep=2)
    v1, v2, v3 = (_served("ula-8", v) for v in ("v1", "v2", "v3"))
    registry.install(v1)
    assert registry.add(v2) is None
    assert registry.find("ula-8") is v1 and registry.find("ula-8@v2") is v2
    assert registry.pinned("ula-8", "v2") is v2 and not registry.is_current(v2)
    assert [s.name for s in registry.loaded()] == ["ula-8@v1", "ula-8@v2"]
    assert registry.add(v3) is v2  # one spare a model: the caller stops the one it replaces
    assert registry.spare("ula-8") is v3 and registry.get("ula-8", "v2") is None
    assert registry.install(v3) == [] and registry.spare("ula-8") is None
    assert registry.find("ula-8") is v3 and [s.name for s in registry.loaded()] == [
        "ula-8@v1",
        "ula-8@v3",
    ]


def test_a_version_is_the_declared_one_or_the_manifests_digest(tmp_path: Path) -> None:
    (tmp_path / "manifest.json").write_text('{"model_id": "ula-8"}')
    digest = bundle_version(tmp_path)
    assert len(digest) == 12 and int(digest, 16) >= 0
    (tmp_path / "manifest.json").write_text('{"model_id": "ula-8", "version": "2027-01"}')
    assert bundle_version(tmp_path) == "2027-01"
    (tmp_path / "manifest.json").write_text('{"version": "a@b"}')
    with pytest.raises(BundleError, match="declared version"):
        bundle_version(tmp_path)


# --- the reload endpoint, in process ----------------------------------------------------------


@pytest.fixture
def models(tiny_store: CsiStore, tmp_path: Path) -> Path:
    root = tmp_path / "models"
    write_knn_bundle(tiny_store, 8, root / KNN)
    return root


def _frame_body() -> bytes:
    return features_bytes(frames_at(np.array([[-800.0, 1800.0]]), 8)[0], "cartesian")


async def _locate(client: httpx.AsyncClient, t: float, **query: Any) -> httpx.Response:
    return await client.post(
        "/locate",
        content=_frame_body(),
        params={"timestamp": t, "layout": "cartesian", **query},
        headers={"content-type": "application/octet-stream"},
    )


def test_a_reload_swaps_new_sessions_onto_the_new_version_and_pinned_ones_stay(
    models: Path, tiny_store: CsiStore, tmp_path: Path
) -> None:
    async def run() -> None:
        async with in_process(models, admin_keys=["ops:secret"]) as (app, client):
            old = (await client.get("/models")).json()[0]
            assert old["current"] and len(old["version"]) == 12
            sid = (await client.post("/sessions", json={"model": KNN})).json()["session_id"]
            assert (await _locate(client, 0.0, session_id=sid)).json()["model_version"] == old[
                "version"
            ]
            same = await client.post("/admin/models/reload", headers=ADMIN)
            assert same.status_code == 200, same.text
            assert same.json()["bundles"][0]["outcome"] == "unchanged"

            replace_bundle(tiny_store, models / KNN, tmp_path / "v2", seed=1)
            r = await client.post("/admin/models/reload", headers=ADMIN)
            assert r.status_code == 200, r.text
            (bundle,) = r.json()["bundles"]
            new = bundle["version"]
            assert bundle["outcome"] == "loaded" and new != old["version"]
            assert r.json()["current"] == [f"{KNN}@{new}"]
            listed = {(m["version"], m["current"]) for m in (await client.get("/models")).json()}
            assert listed == {(old["version"], False), (new, True)}

            pinned = await _locate(client, 0.2, session_id=sid)
            assert pinned.json()["model_version"] == old["version"]
            fresh = (await client.post("/sessions", json={"model": KNN})).json()
            assert fresh["model_version"] == new
            assert (await _locate(client, 0.0, model=f"{KNN}@{old['version']}")).status_code == 200
            unknown = await _locate(client, 0.0, model=f"{KNN}@000000000000")
            assert unknown.status_code == 404 and "unknown version" in unknown.json()["detail"]
            metrics = (await client.get("/metrics")).text
            assert f'hynn_model_version{{model="{KNN}",version="{new}"}} 1.0' in metrics
            # The old version retires at the next one (two kept): its session hears 409, and a
            # reset moves it to the current version.
            replace_bundle(tiny_store, models / KNN, tmp_path / "v3", seed=2)
            assert (await client.post("/admin/models/reload", headers=ADMIN)).status_code == 200
            gone = await _locate(client, 0.4, session_id=sid)
            assert gone.status_code == 409 and "reset the session" in gone.json()["detail"]
            reset = await client.post(f"/sessions/{sid}/reset", json={})
            newest = app.state.hynn.models.find(KNN).version
            assert reset.json()["model_version"] == newest
            assert (await _locate(client, 0.6, session_id=sid)).json()["model_version"] == newest

    asyncio.run(run())


def test_a_bundle_that_fails_verification_changes_nothing(
    models: Path, tiny_store: CsiStore, tmp_path: Path
) -> None:
    async def run() -> None:
        async with in_process(models, admin_keys=["ops:secret"]) as (app, client):
            before = app.state.hynn.models.find(KNN).name
            # A new version whose graph gives no finite position: its probe frame fails.
            replace_bundle(tiny_store, models / KNN, tmp_path / "nan", seed=1)
            fingerprints = tiny_store.features(slice(None), 8, "cartesian")
            positions = np.full((len(fingerprints), 2), np.nan)
            onnx.save(knn_graph(fingerprints, positions), models / KNN / "model.onnx")
            BundleManifest.load(models / KNN, verify=False).write(models / KNN)
            r = await client.post("/admin/models/reload", headers=ADMIN)
            assert r.status_code == 422
            (bundle,) = r.json()["bundles"]
            assert bundle["outcome"] == "failed" and "not finite" in bundle["detail"]
            assert "not finite" in r.json()["detail"]
            # One whose file does not match its manifest's checksum.
            replace_bundle(tiny_store, models / KNN, tmp_path / "bad", seed=2)
            with (models / KNN / "model.onnx").open("ab") as f:
                f.write(b"\0")
            r = await client.post("/admin/models/reload", headers=ADMIN)
            assert r.status_code == 422 and "sha256" in r.json()["bundles"][0]["detail"]
            # One whose graph ONNX Runtime cannot read.
            (models / KNN / "model.onnx").write_bytes(b"not a graph")
            BundleManifest.load(models / KNN, verify=False).write(models / KNN)
            r = await client.post("/admin/models/reload", headers=ADMIN)
            assert r.status_code == 422 and r.json()["bundles"][0]["outcome"] == "failed"
            # A second bundle of the same model id.
            shutil.copytree(tmp_path / "bad", models / "copy")
            r = await client.post("/admin/models/reload", headers=ADMIN)
            assert r.status_code == 422 and "one bundle per model id" in r.json()["detail"]
            assert app.state.hynn.models.find(KNN).name == before
            assert [s.name for s in app.state.hynn.models.loaded()] == [before]
            ok = await _locate(client, 0.0, model=KNN)
            assert ok.status_code == 200 and ok.json()["model_version"] in before

    asyncio.run(run())


def test_the_reload_needs_an_admin_key_and_is_off_without_admin_keys(models: Path) -> None:
    async def run() -> None:
        async with in_process(models) as (_, client):
            off = await client.post("/admin/models/reload", headers=ADMIN)
            assert off.status_code == 403 and "no admin keys" in off.json()["detail"]
        async with in_process(models, admin_keys=["ops:secret"], api_keys=["fleet:k"]) as (
            _,
            client,
        ):
            for headers in ({}, {"X-API-Key": "k"}, {"X-API-Key": "wrong"}):
                r = await client.post("/admin/models/reload", headers=headers)
                assert r.status_code == 401 and "admin key" in r.json()["detail"]
            assert (await client.post("/admin/models/reload", headers=ADMIN)).status_code == 200

    asyncio.run(run())


def test_a_session_stored_before_versions_is_pinned_at_its_next_frame(models: Path) -> None:
    async def run() -> None:
        store = MemorySessionStore()
        async with in_process(models, store=store) as (app, client):
            legacy = SessionRecord.model_validate(json.loads('{"model_id": "ula-8-knn"}'))
            assert legacy.model_version is None
            await store.create(legacy)
            info = (await client.get(f"/sessions/{legacy.session_id}")).json()
            assert info["model_version"] is None and info["n_antennas"] == 8
            r = await _locate(client, 0.0, session_id=legacy.session_id)
            current = app.state.hynn.models.find(KNN).version
            assert r.json()["model_version"] == current
            assert (await store.get(legacy.session_id)).model_version == current

    asyncio.run(run())


# --- previous versions: MODELS/.previous, found by a miss only ---------------------------------


@contextlib.asynccontextmanager
async def _pinned_session(
    models: Path, store: MemorySessionStore
) -> AsyncIterator[tuple[str, str]]:
    """A session started on a server of ``models``: its id and version. The server runs on
    (the memory store lives with it): the next server started is the restarted one."""
    async with in_process(models, store=store) as (_, client):
        started = (await client.post("/sessions", json={"model": KNN})).json()
        assert (await _locate(client, 0.0, session_id=started["session_id"])).status_code == 200
        yield started["session_id"], started["model_version"]


def test_a_restarted_server_serves_a_previous_version_to_its_sessions_only(
    models: Path, tiny_store: CsiStore, tmp_path: Path
) -> None:
    async def run() -> None:
        store = MemorySessionStore()
        async with _pinned_session(models, store) as (sid, old):
            # Restarted with a new version current and the former folder under .previous.
            shutil.copytree(models, tmp_path / "before")
            replace_bundle(tiny_store, models / KNN, tmp_path / "v2", seed=1)
            shutil.move(tmp_path / "before", models / ".previous" / "before")
            async with in_process(models, store=store, admin_keys=["ops:secret"]) as (_, client):
                (listed,) = (await client.get("/models")).json()
                new = listed["version"]
                assert new != old and listed["current"]
                answers = [await _locate(client, 0.2 * i, session_id=sid) for i in range(1, 5)]
                assert [r.status_code for r in answers] == [200] * 4, answers[0].text
                assert {r.json()["model_version"] for r in answers} == {old}
                fresh = (await client.post("/sessions", json={"model": KNN})).json()
                assert fresh["model_version"] == new
                assert (await _locate(client, 0.0, model=KNN)).json()["model_version"] == new
                models_now = (await client.get("/models")).json()
                assert {(m["version"], m["current"]) for m in models_now} == {
                    (old, False),
                    (new, True),
                }
                # A reload reads the folder's own bundles: the previous version stays spare.
                r = await client.post("/admin/models/reload", headers=ADMIN)
                assert [b["outcome"] for b in r.json()["bundles"]] == ["unchanged"]
                assert r.json()["current"] == [f"{KNN}@{new}"]

    asyncio.run(run())


def test_a_previous_version_that_fails_its_checksum_is_a_409_not_a_500(
    models: Path, tiny_store: CsiStore, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    async def run() -> None:
        store = MemorySessionStore()
        async with _pinned_session(models, store) as (sid, old):
            previous = models / ".previous"
            shutil.copytree(models / KNN, previous / f"{KNN}-old")  # a bundle itself, this time
            replace_bundle(tiny_store, models / KNN, tmp_path / "v2", seed=1)
            with (previous / f"{KNN}-old" / "model.onnx").open("ab") as f:
                f.write(b"\0")
            (previous / "junk").mkdir()  # a folder that is no bundle: not read
            (previous / "torn").mkdir()
            (previous / "torn" / "manifest.json").write_text("not json")
            async with in_process(models, store=store) as (app, client):
                refused = await _locate(client, 0.2, session_id=sid)
                assert refused.status_code == 409 and "reset the session" in refused.text
                errors = [str(getattr(r, "error", "")) for r in caplog.records]
                assert any("sha256" in e and f"{KNN}-old" in e for e in errors), errors
                assert old not in {s.version for s in app.state.hynn.models.loaded()}
                reset = await client.post(f"/sessions/{sid}/reset", json={})
                assert reset.status_code == 200 and reset.json()["model_version"] != old
                assert (await _locate(client, 0.4, session_id=sid)).status_code == 200

    asyncio.run(run())
