"""The session store going away and coming back: 503 with Retry-After on the session routes,
never a 500, /readyz still ready (stateless serving goes on), and the sessions resume (Redis
with its append-only file) once it is back."""

from __future__ import annotations

import asyncio
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from service.store.records import SessionRecord, StoreUnavailable
from service.store.redis import RedisSessionStore
from tests.service.conftest import free_port, in_process, start_redis
from tests.service.frames import csi_json, frames_at

HERE_MM = np.array([[-800.0, 1800.0]])


class AwayStore:
    """A session store that cannot be reached."""

    async def _away(self, *args: Any) -> Any:
        raise StoreUnavailable("session store unreachable: connection refused")

    create = get = delete = count = ping = poll_owner = sessions_of = _away

    async def update(self, session_id: str, change: Callable[[SessionRecord], Any]) -> Any:
        return await self._away()

    async def close(self) -> None:
        return None


def test_an_unreachable_store_is_a_503_with_retry_after_on_every_session_route(
    models_dir: Path,
) -> None:
    h = frames_at(HERE_MM, 8)[0]

    async def run() -> list[tuple[str, int, str | None, str]]:
        out = []
        async with in_process(models_dir, store=AwayStore()) as (_, client):
            ready = await client.get("/readyz")  # ready: stateless /locate still serves
            assert ready.status_code == 200 and ready.json()["session_store"] == "unavailable"
            stateless = await client.post("/locate", json={"model": "ula-8", "csi": csi_json(h)})
            assert stateless.status_code == 200, stateless.text
            scrape = await client.get("/metrics")  # scraped, the store's absence counted
            assert scrape.status_code == 200, scrape.text
            assert 'hynn_refusals_total{reason="store_unavailable"} 1.0' in scrape.text
            for method, path, body in (
                ("POST", "/sessions", {"model": "ula-8"}),
                ("GET", "/sessions/abc", None),
                ("POST", "/locate", {"session_id": "abc", "timestamp": 0.0, "csi": csi_json(h)}),
                (
                    "POST",
                    "/locate/batch",
                    {"session_id": "abc", "frames": [{"timestamp": 0.0, "csi": csi_json(h)}]},
                ),
            ):
                r = await client.request(method, path, json=body)
                out.append((path, r.status_code, r.headers.get("Retry-After"), r.json()["detail"]))
        return out

    for path, status, retry_after, detail in asyncio.run(run()):
        assert status == 503, (path, status, detail)
        assert retry_after is not None and float(retry_after) > 0, path
        assert "session store unreachable" in detail, path


def test_a_redis_restart_raises_store_unavailable_then_the_session_resumes(tmp_path: Path) -> None:
    port = free_port()
    proc = start_redis(tmp_path, port, appendonly=True).process

    async def run() -> None:
        nonlocal proc
        store = RedisSessionStore(f"redis://127.0.0.1:{port}/0", prefix="outage")
        record = SessionRecord(model_id="ula-8", frames=7)
        await store.create(record)
        proc.terminate()
        proc.wait(10)
        for call in (store.get(record.session_id), store.ping(), store.count()):
            with pytest.raises(StoreUnavailable, match="session store unavailable: unreachable"):
                await call
        proc = start_redis(tmp_path, port, appendonly=True).process  # the same append-only file
        back = await store.get(record.session_id)
        assert back.frames == 7 and back.session_id == record.session_id
        await store.close()

    try:
        asyncio.run(run())
    finally:
        proc.terminate()
        proc.wait(10)
