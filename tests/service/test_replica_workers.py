"""A replica of two uvicorn workers (``hynn serve --workers 2``, a real Redis): one reload call
reaches both workers, and /metrics answers the frames of both; and in process, what a worker
does with a reload it cannot follow (:mod:`service.replica`)."""

from __future__ import annotations

import asyncio
import time
from collections.abc import Awaitable, Callable, Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from prometheus_client.multiprocess import MultiProcessCollector

from csi.store import CsiStore
from service.inference.model import bundle_version
from service.replica import MULTIPROC_ENV, ReplicaFolder
from tests.conftest import eventually
from tests.service.bundles import replace_bundle, write_knn_bundle
from tests.service.conftest import Redis, Server, in_process, start_server
from tests.service.frames import features_bytes, frames_at

KNN = "ula-8-knn"
ADMIN = {"X-API-Key": "secret"}


@pytest.fixture
def replica(
    redis_server: Redis, tiny_store: CsiStore, tmp_path: Path
) -> Iterator[tuple[Server, Path, Path]]:
    """The server, its models folder and the replica's folder, once both workers are ready."""
    models = tmp_path / "models"
    write_knn_bundle(tiny_store, 8, models / KNN)
    tmp = tmp_path / "tmp"  # where ``hynn serve`` makes the replica's folder
    tmp.mkdir()
    server = start_server(
        models,
        tmp_path / "server.log",
        *("--workers", "2", "--session-store", redis_server.url),
        env={"HYNN_ADMIN_KEYS": '["ops:secret"]', "TMPDIR": str(tmp)},
    )
    try:
        (folder,) = tmp.glob("hynn-workers-*")
        eventually(
            lambda: len(_workers(folder)) == 2 and all(w["ready"] for w in _workers(folder)),
            timeout_s=30,
            what="both workers ready",
        )
        yield server, models, folder
    finally:
        server.stop()
    assert not folder.exists()  # hynn serve removes the replica's folder when it stops


def _workers(folder: Path) -> list[dict[str, Any]]:
    """The snapshots of the replica's live workers."""
    return list(ReplicaFolder(folder).snapshots().values())


def _one_shot(server: Server) -> httpx.Client:
    """A client opening a connection per request: each is accepted by either worker."""
    return server.client(limits=httpx.Limits(max_keepalive_connections=0))


def test_one_reload_call_reaches_both_workers(
    replica: tuple[Server, Path, Path], tiny_store: CsiStore, tmp_path: Path
) -> None:
    server, models, folder = replica
    with _one_shot(server) as client:
        (old,) = client.get("/models").json()
        replace_bundle(tiny_store, models / KNN, tmp_path / "v2", seed=1)
        r = client.post("/admin/models/reload", headers=ADMIN)
        assert r.status_code == 200, r.text
        answer = r.json()
        (bundle,) = answer["bundles"]
        new = bundle["version"]
        assert bundle["outcome"] == "loaded" and new != old["version"]
        assert answer["generation"] == 1 and "2 of 2 workers serve it" in answer["detail"]
        assert [w["current"] for w in answer["workers"]] == [[f"{KNN}@{new}"]] * 2
        for _ in range(40):  # every request, to either worker, sees the new version current
            listed = {(m["version"], m["current"]) for m in client.get("/models").json()}
            assert listed == {(old["version"], False), (new, True)}
    assert {w["generation"] for w in _workers(folder)} == {1}


def test_metrics_count_the_frames_of_both_workers(replica: tuple[Server, Path, Path]) -> None:
    server, _, folder = replica
    body = features_bytes(frames_at(np.array([[-800.0, 1800.0]]), 8)[0], "cartesian")
    sent = 0

    def frames_by_worker() -> dict[str, float]:
        """Each worker's own frames counter, from its file in the replica's folder."""
        out = {}
        for path in folder.glob("counter_*.db"):
            for metric in MultiProcessCollector.merge([str(path)]):
                for s in metric.samples:
                    if s.name == "hynn_frames_total":
                        out[path.stem] = out.get(path.stem, 0.0) + s.value
        return out

    with _one_shot(server) as client:

        def both_served() -> bool:
            nonlocal sent
            for _ in range(10):
                r = client.post(
                    "/locate",
                    content=body,
                    params={"timestamp": 0.0, "layout": "cartesian", "model": KNN},
                    headers={"content-type": "application/octet-stream"},
                )
                assert r.status_code == 200, r.text
                sent += 1
            return len([n for n in frames_by_worker().values() if n > 0]) == 2

        eventually(both_served, timeout_s=30, what="frames served by both workers")
        for _ in range(3):  # whichever worker answers the scrape counts every frame
            metrics = client.get("/metrics").text
            assert f'hynn_frames_total{{model="{KNN}"}} {float(sent)}' in metrics
    assert sum(frames_by_worker().values()) == sent


def test_a_worker_follows_the_replicas_versions_or_stops_serving(
    tiny_store: CsiStore, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """One worker in this process, another's reloads written into its replica's folder: the
    versions the other made current become current here (a version verified here but not
    there stays loaded, not current), and a version it cannot serve makes it not ready."""
    from service.api import admin

    models, folder = tmp_path / "models", tmp_path / "replica"
    write_knn_bundle(tiny_store, 8, models / KNN)
    folder.mkdir()
    monkeypatch.setenv(MULTIPROC_ENV, str(folder))
    monkeypatch.setattr(admin, "RETRY_INTERVAL_S", 0.5)
    other = ReplicaFolder(folder, pid=1)

    async def until(check: Callable[[], Awaitable[bool]], what: str) -> None:
        deadline = time.monotonic() + 20
        while not await check():
            assert time.monotonic() < deadline, what
            await asyncio.sleep(0.1)

    async def run() -> None:
        async with in_process(models) as (app, client):
            state = app.state.hynn

            async def listed() -> set[tuple[str, bool]]:
                return {(m["version"], m["current"]) for m in (await client.get("/models")).json()}

            (old,) = (v for v, _ in await listed())
            replace_bundle(tiny_store, models / KNN, tmp_path / "v2", seed=1)
            new = bundle_version(models / KNN)
            other.publish([f"{KNN}@{old}"])  # the other worker refused the new bundle

            async def stays_old() -> bool:
                return state.loader.generation == 1 and await listed() == {
                    (old, True),
                    (new, False),
                }

            await until(stays_old, "the other worker's version current, the new one loaded")
            other.publish([f"{KNN}@000000000000"])  # a version this worker does not have

            async def stopped() -> bool:
                return not state.ready and state.loader.generation == 2

            await until(stopped, "not ready")
            ready = await client.get("/readyz")
            assert ready.status_code == 503 and "000000000000" in ready.json()["detail"]
            body = features_bytes(frames_at(np.array([[-800.0, 1800.0]]), 8)[0], "cartesian")
            located = await client.post(
                "/locate",
                content=body,
                params={"timestamp": 0.0, "layout": "cartesian"},
                headers={"content-type": "application/octet-stream"},
            )
            assert located.status_code == 503
            other.publish([f"{KNN}@{new}"])

            async def serves_new() -> bool:
                return state.ready and await listed() == {(old, False), (new, True)}

            await until(serves_new, "ready again, on the new version")
            (mine,) = ReplicaFolder(folder).snapshots().values()
            assert mine["generation"] == 3 and mine["current"] == [f"{KNN}@{new}"]

    asyncio.run(run())
