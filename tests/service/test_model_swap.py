"""A new model version swapped in under load: a real ``hynn serve`` takes about 200 frames/s
through several sessions while a new bundle version is copied into its models folder and
loaded with ``POST /admin/models/reload``. No frame fails, the sessions started before keep
their version, the ones started after get the new one, and the alias switches once."""

from __future__ import annotations

import asyncio
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import numpy as np
import pytest

from csi.store import CsiStore
from tests.service.bundles import put_in_place, write_knn_bundle
from tests.service.conftest import Server, start_server
from tests.service.frames import features_bytes, frames_at

pytestmark = pytest.mark.slow

OLD_SESSIONS, NEW_SESSIONS = 4, 2
SESSION_HZ, STATELESS_HZ = 40.0, 40.0  # 4 x 40 + 40 = 200 frames/s, then 280 after the swap
RUN_S, SWAP_AT_S = 3.0, 1.0
KNN = "ula-8-knn"
BODY = features_bytes(frames_at(np.array([[-800.0, 1800.0]]), 8)[0], "cartesian")


@pytest.fixture
def swap_server(tiny_store: CsiStore, tmp_path: Path) -> Iterator[tuple[Server, Path]]:
    """A server of one k-NN bundle, and (``tmp_path / "v2"``) a new version of it."""
    models = tmp_path / "models"
    write_knn_bundle(tiny_store, 8, models / KNN)
    write_knn_bundle(tiny_store, 8, tmp_path / "v2", model_id=KNN, seed=1)
    keys = tmp_path / "admin-keys"
    keys.write_text("ops:secret\n")
    server = start_server(models, tmp_path / "server.log", "--admin-keys-file", str(keys))
    yield server, models
    server.stop()


@dataclass
class Tally:
    sent: int = 0
    failed: list[str] = field(default_factory=list)
    versions: dict[str, list[str]] = field(default_factory=dict)  # who -> answers' versions
    answered_at: list[float] = field(default_factory=list)  # the loop's clock
    reload: tuple[float, float] = (0.0, 0.0)  # when the reload was sent and answered


async def _robot(
    client: httpx.AsyncClient, tally: Tally, who: str, query: dict[str, str], hz: float, end: float
) -> None:
    """Frames at ``hz`` (as far as the machine keeps up) until ``end``, on the loop's clock;
    each is answered before the next goes."""
    loop = asyncio.get_running_loop()
    start, n = loop.time(), 0
    while loop.time() < end:
        await asyncio.sleep(max(0.0, start + n / hz - loop.time()))
        tally.sent += 1
        try:
            r = await client.post(
                "/locate",
                content=BODY,
                params={**query, "timestamp": n / hz, "layout": "cartesian"},
                headers={"content-type": "application/octet-stream"},
            )
        except httpx.HTTPError as exc:
            tally.failed.append(f"{who}: {type(exc).__name__}: {exc}")
        else:
            if r.status_code != 200:
                tally.failed.append(f"{who}: {r.status_code} {r.text}")
            else:
                tally.versions.setdefault(who, []).append(r.json()["model_version"])
                tally.answered_at.append(loop.time())
        n += 1


async def _session(client: httpx.AsyncClient) -> str:
    r = await client.post("/sessions", json={"model": KNN})
    assert r.status_code == 201, r.text
    return str(r.json()["session_id"])


async def _swap_then_new_sessions(
    client: httpx.AsyncClient, tally: Tally, models: Path, end: float
) -> tuple[dict[str, object], list[str]]:
    """Copy the new version in, reload, then start new sessions sending until ``end``."""
    await asyncio.sleep(SWAP_AT_S)
    await asyncio.to_thread(put_in_place, models.parent / "v2", models / KNN)
    loop = asyncio.get_running_loop()
    sent = loop.time()
    r = await client.post("/admin/models/reload", headers={"X-API-Key": "secret"})
    tally.reload = (sent, loop.time())
    assert r.status_code == 200, r.text
    new = [await _session(client) for _ in range(NEW_SESSIONS)]
    robots = [_robot(client, tally, sid, {"session_id": sid}, SESSION_HZ, end) for sid in new]
    await asyncio.gather(*robots)
    return r.json(), new


def test_a_swap_under_200_frames_per_s_fails_no_frame(swap_server: tuple[Server, Path]) -> None:
    server, models = swap_server

    async def run() -> tuple[Tally, list[str], list[str], dict[str, object], float]:
        limits = httpx.Limits(max_connections=32)
        async with httpx.AsyncClient(base_url=server.url, timeout=10.0, limits=limits) as client:
            old = [await _session(client) for _ in range(OLD_SESSIONS)]
            tally = Tally()
            started = time.perf_counter()
            end = asyncio.get_running_loop().time() + RUN_S
            robots = [_robot(client, tally, s, {"session_id": s}, SESSION_HZ, end) for s in old]
            robots.append(_robot(client, tally, "alias", {"model": KNN}, STATELESS_HZ, end))
            swap = _swap_then_new_sessions(client, tally, models, end)
            *_, (answer, new) = await asyncio.gather(*robots, swap)
            elapsed = time.perf_counter() - started
            for sid in [*old, *new]:  # what the sessions say of themselves afterwards
                info = (await client.get(f"/sessions/{sid}")).json()
                tally.versions.setdefault(sid, []).append(info["model_version"])
        return tally, old, new, answer, elapsed

    tally, old, new, answer, elapsed = asyncio.run(run())
    during = sum(tally.reload[0] <= t <= tally.reload[1] for t in tally.answered_at)
    print(
        f"\nswap under load: {tally.sent} frames in {elapsed:.1f} s "
        f"({tally.sent / elapsed:.0f}/s), {len(tally.failed)} failed; {during} answered during "
        f"the {tally.reload[1] - tally.reload[0]:.2f} s of the reload"
    )
    assert not tally.failed, tally.failed[:5]
    assert during > 0  # the swap happened under load
    (bundle,) = answer["bundles"]  # type: ignore[call-overload]
    new_version = bundle["version"]
    old_versions = {v for sid in old for v in tally.versions[sid]}
    assert len(old_versions) == 1 and new_version not in old_versions
    assert all(set(tally.versions[sid]) == {new_version} for sid in new)
    assert all(len(tally.versions[sid]) > 10 for sid in new)
    # The alias switched once: the old version's answers, then only the new one's.
    alias = tally.versions["alias"]
    switch = alias.index(new_version)
    assert set(alias[:switch]) == old_versions and set(alias[switch:]) == {new_version}
