"""Replicas that disagree on a model's version during a rolling upgrade: two apps in this process
share a models folder and a session store, and only one of them has reloaded. A session started
on that one is pinned to the new version; its frames sent to the other are served by the new
version (loaded there on the miss, verified, not made current), not refused with a 409."""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest

import service.inference.loading as loading
from csi.store import CsiStore
from service.inference.loading import Loader
from service.store.memory import MemorySessionStore
from tests.service.bundles import replace_bundle, write_knn_bundle
from tests.service.conftest import in_process
from tests.service.frames import features_bytes, frames_at

KNN = "ula-8-knn"
ADMIN = {"X-API-Key": "secret"}
BODY = features_bytes(frames_at(np.array([[-800.0, 1800.0]]), 8)[0], "cartesian")


@pytest.fixture
def models(tiny_store: CsiStore, tmp_path: Path) -> Path:
    root = tmp_path / "models"
    write_knn_bundle(tiny_store, 8, root / KNN)
    return root


async def _locate(client: httpx.AsyncClient, t: float, **query: Any) -> httpx.Response:
    return await client.post(
        "/locate",
        content=BODY,
        params={"timestamp": t, "layout": "cartesian", **query},
        headers={"content-type": "application/octet-stream"},
    )


async def _session(client: httpx.AsyncClient) -> dict[str, Any]:
    r = await client.post("/sessions", json={"model": KNN})
    assert r.status_code == 201, r.text
    return dict(r.json())


@contextlib.asynccontextmanager
async def _replicas(
    models: Path,
) -> AsyncIterator[tuple[httpx.AsyncClient, Any, httpx.AsyncClient]]:
    """Two replicas (in process) sharing ``models`` and one session store, with an admin key:
    replica a's client, replica b's app and client."""
    settings: dict[str, Any] = {"store": MemorySessionStore(), "admin_keys": ["ops:secret"]}
    async with (
        in_process(models, **settings) as (_, a),
        in_process(models, **settings) as (app_b, b),
    ):
        yield a, app_b, b


def _listed(models: list[dict[str, Any]]) -> set[tuple[str, bool]]:
    return {(m["version"], m["current"]) for m in models}


def test_a_session_from_the_upgraded_replica_is_served_by_one_that_has_not_reloaded(
    models: Path, tiny_store: CsiStore, tmp_path: Path
) -> None:
    async def run() -> None:
        async with _replicas(models) as (a, app_b, b):
            old = (await _session(a))["model_version"]
            replace_bundle(tiny_store, models / KNN, tmp_path / "v2", seed=1)
            assert (await a.post("/admin/models/reload", headers=ADMIN)).status_code == 200
            fresh = await _session(a)
            new = fresh["model_version"]
            assert new != old
            # Its frames, all sent to the replica that has not reloaded: the new version.
            answers = [await _locate(b, 0.2 * i, session_id=fresh["session_id"]) for i in range(5)]
            assert [r.status_code for r in answers] == [200] * 5, answers[0].text
            assert {r.json()["model_version"] for r in answers} == {new}
            # Loaded there, not current: b's alias and new sessions stay on its own version.
            assert _listed((await b.get("/models")).json()) == {(old, True), (new, False)}
            assert (await _session(b))["model_version"] == old
            assert (await _locate(b, 0.0, model=KNN)).json()["model_version"] == old
            assert (await _locate(b, 0.0, model=f"{KNN}@{new}")).json()["model_version"] == new
            metrics = (await b.get("/metrics")).text
            assert f'hynn_model_version{{model="{KNN}",version="{new}"}} 0.0' in metrics
            # b's own reload makes it current, with nothing left to load.
            r = await b.post("/admin/models/reload", headers=ADMIN)
            assert r.status_code == 200, r.text
            assert [x["outcome"] for x in r.json()["bundles"]] == ["loaded"]
            assert r.json()["current"] == [f"{KNN}@{new}"]
            assert _listed((await b.get("/models")).json()) == {(old, False), (new, True)}
            assert app_b.state.hynn.models.spare(KNN) is None

    asyncio.run(run())


def test_concurrent_misses_wait_for_one_load(
    models: Path, tiny_store: CsiStore, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    async def run() -> None:
        async with _replicas(models) as (a, app_b, b):
            replace_bundle(tiny_store, models / KNN, tmp_path / "v2", seed=1)
            assert (await a.post("/admin/models/reload", headers=ADMIN)).status_code == 200
            sessions = [(await _session(a))["session_id"] for _ in range(6)]
            loads: list[Path] = []
            real_load = Loader.load

            async def counted(self: Loader, path: Path) -> Any:
                loads.append(path)
                return await real_load(self, path)

            monkeypatch.setattr(Loader, "load", counted)
            answers = await asyncio.gather(*(_locate(b, 0.0, session_id=s) for s in sessions))
            assert [r.status_code for r in answers] == [200] * len(sessions)
            assert len({r.json()["model_version"] for r in answers}) == 1
            assert loads == [models / KNN]

    asyncio.run(run())


def test_a_version_not_in_the_folder_is_refused_and_the_folder_read_once_a_second(
    models: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    async def run() -> None:
        async with in_process(models) as (app, client):
            scans: list[Path] = []
            real_scan = loading._scan

            def counted(folder: Path) -> Any:
                scans.append(folder)
                return real_scan(folder)

            monkeypatch.setattr(loading, "_scan", counted)
            for _ in range(5):
                unknown = await _locate(client, 0.0, model=f"{KNN}@000000000000")
                assert unknown.status_code == 404 and "unknown version" in unknown.text
            assert len(scans) == 1
            # Nor does a made-up model id: the misses of the second share that one reading.
            for i in range(5):
                assert (await _locate(client, 0.0, model=f"made-up-{i}@v")).status_code == 404
            assert len(scans) == 1
            app.state.hynn.loader.rescan_interval_s = 0.0
            assert (await _locate(client, 0.0, model=f"{KNN}@000000000000")).status_code == 404
            assert len(scans) == 2

    asyncio.run(run())


def test_a_version_that_fails_its_checks_on_the_miss_is_not_served(
    models: Path, tiny_store: CsiStore, tmp_path: Path
) -> None:
    async def run() -> None:
        async with _replicas(models) as (a, app_b, b):
            replace_bundle(tiny_store, models / KNN, tmp_path / "v2", seed=1)
            assert (await a.post("/admin/models/reload", headers=ADMIN)).status_code == 200
            fresh = await _session(a)
            with (models / KNN / "model.onnx").open("ab") as f:  # no longer its checksum
                f.write(b"\0")
            refused = await _locate(b, 0.0, session_id=fresh["session_id"])
            assert refused.status_code == 409 and "reset the session" in refused.text
            loaded = {s.version for s in app_b.state.hynn.models.loaded()}
            assert fresh["model_version"] not in loaded
            assert app_b.state.hynn.models.spare(KNN) is None

    asyncio.run(run())
