"""Bounds on what a client sends (issue 35): idempotent session frames, timestamps a session
needs, ranges of poses, areas and timestamps, a body limit per route and the frame budget on
HTTP. In-process apps (the same routes and middleware as ``hynn serve``)."""

from __future__ import annotations

import asyncio
import math
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any

import httpx
import msgpack
import numpy as np
import orjson
import pytest
import yaml

from csi.geometry import N_ANTENNAS, N_SUBCARRIERS
from service.settings import Settings
from tests.service.conftest import ROOT, in_process
from tests.service.frames import csi_json, features_bytes, frames_at, straight_route_mm

KNN8 = "ula-8-knn"
ROUTE = frames_at(straight_route_mm((-800.0, 1500.0), (10.0, 5.0), 6), 8)


def _frame(i: int, **extra: Any) -> dict[str, Any]:
    return {"csi": csi_json(ROUTE[i], "cartesian"), **extra}


async def _session(client: httpx.AsyncClient, **body: Any) -> str:
    r = await client.post("/sessions", json={"model": KNN8, **body})
    assert r.status_code == 201, r.text
    sid: str = r.json()["session_id"]
    return sid


def _run(models: Path, test: Any, **settings: Any) -> None:
    async def go() -> None:
        async with in_process(models, **settings) as (_, client):
            await test(client)

    asyncio.run(go())


# --- idempotent session frames ----------------------------------------------------------------


def test_the_same_frame_again_is_a_replay_and_another_at_its_timestamp_is_409(
    models_dir: Path,
) -> None:
    async def test(client: httpx.AsyncClient) -> None:
        sid = await _session(client)
        first = await client.post("/locate", json={"session_id": sid, **_frame(0, timestamp=1.0)})
        assert first.status_code == 200, first.text
        again = await client.post("/locate", json={"session_id": sid, **_frame(0, timestamp=1.0)})
        assert again.status_code == 200
        assert again.json()["filtered"] == first.json()["filtered"]
        other = await client.post("/locate", json={"session_id": sid, **_frame(3, timestamp=1.0)})
        assert other.status_code == 409, other.text
        assert (
            "a different frame with timestamp 1.0 s was already applied" in other.json()["detail"]
        )
        # ...also as the first frame of a batch, and with other odometry
        odo = {"v": 0.5, "omega": 0.0, "v_var": 0.01, "omega_var": 0.01}
        batch = {"session_id": sid, "frames": [_frame(0, timestamp=1.0, odometry=odo)]}
        r = await client.post("/locate/batch", json=batch)
        assert r.status_code == 409 and "different frame" in r.json()["detail"]
        info = (await client.get(f"/sessions/{sid}")).json()
        assert info["frames"] == 1 and info["last_timestamp"] == 1.0  # nothing applied twice
        nxt = await client.post("/locate", json={"session_id": sid, **_frame(1, timestamp=1.2)})
        assert nxt.status_code == 200
        assert (await client.get(f"/sessions/{sid}")).json()["frames"] == 2

    _run(models_dir, test)


def test_a_session_batch_needs_increasing_timestamps(models_dir: Path) -> None:
    async def test(client: httpx.AsyncClient) -> None:
        sid = await _session(client)
        frames = [_frame(0, timestamp=1.0), _frame(1, timestamp=1.0)]
        r = await client.post("/locate/batch", json={"session_id": sid, "frames": frames})
        assert r.status_code == 422 and "frames 0 and 1 share the timestamp" in r.text
        assert (await client.get(f"/sessions/{sid}")).json()["frames"] == 0
        stateless = await client.post("/locate/batch", json={"model": KNN8, "frames": frames})
        assert stateless.status_code == 200  # no session, no clock

    _run(models_dir, test)


# --- a session frame needs its timestamp --------------------------------------------------------


def test_session_frames_without_a_timestamp_are_refused_naming_the_field(
    models_dir: Path,
) -> None:
    async def test(client: httpx.AsyncClient) -> None:
        sid = await _session(client)
        r = await client.post("/locate", json={"session_id": sid, **_frame(0)})
        assert r.status_code == 422 and r.json()["detail"].startswith("timestamp is required")
        packed = msgpack.packb({"session_id": sid, **_frame(0)})
        r = await client.post(
            "/locate", content=packed, headers={"content-type": "application/msgpack"}
        )
        assert r.status_code == 422 and "timestamp is required" in r.text
        frames = [_frame(0, timestamp=1.0), _frame(1)]
        r = await client.post("/locate/batch", json={"session_id": sid, "frames": frames})
        assert r.status_code == 422 and "frames.1.timestamp is required" in r.text
        raw = await client.post(
            "/locate",
            content=features_bytes(ROUTE[0], "cartesian"),
            params={"session_id": sid, "layout": "cartesian"},
            headers={"content-type": "application/octet-stream"},
        )
        assert raw.status_code == 422 and "?timestamp= is required" in raw.text
        assert (await client.get(f"/sessions/{sid}")).json()["frames"] == 0
        # a session fed with timestamps moves on; a stateless frame may still omit it
        for i in range(3):
            ok = await client.post(
                "/locate", json={"session_id": sid, **_frame(i, timestamp=0.2 * i)}
            )
            assert ok.status_code == 200
        assert (await client.get(f"/sessions/{sid}")).json()["frames"] == 3
        stateless = await client.post("/locate", json={"model": KNN8, **_frame(0)})
        assert stateless.status_code == 200 and stateless.json()["timestamp"] == 0.0

    _run(models_dir, test)


# --- ranges -------------------------------------------------------------------------------------


def test_timestamps_outside_their_range_are_refused_and_leave_the_session_usable(
    models_dir: Path,
) -> None:
    async def test(client: httpx.AsyncClient) -> None:
        sid = await _session(client)
        r = await client.post("/locate", json={"session_id": sid, **_frame(0, timestamp=1e12)})
        assert r.status_code == 422 and "10000000000" in r.json()["detail"]
        raw = await client.post(
            "/locate",
            content=features_bytes(ROUTE[0], "cartesian"),
            params={"session_id": sid, "layout": "cartesian", "timestamp": "1.7e12"},
            headers={"content-type": "application/octet-stream"},
        )
        assert raw.status_code == 422 and "timestamp" in raw.json()["detail"]
        odo = {"timestamp": 1e12, "v": 0.5, "omega": 0.0, "v_var": 0.01, "omega_var": 0.01}
        r = await client.post(f"/sessions/{sid}/odometry", json=odo)
        assert r.status_code == 422 and "timestamp" in r.json()["detail"]
        later = await client.post("/locate", json={"session_id": sid, **_frame(1, timestamp=2.0)})
        assert later.status_code == 200, later.text  # the refused ones moved no clock
        top = await client.post(
            "/locate", json={"session_id": sid, **_frame(2, timestamp=1.7e9)}
        )  # Unix time now
        assert top.status_code == 200

    _run(models_dir, test)


def test_poses_and_areas_outside_their_ranges_are_refused(models_dir: Path) -> None:
    ring = [
        [2 * math.cos(2 * math.pi * k / 65), 2 * math.sin(2 * math.pi * k / 65)] for k in range(65)
    ]
    bad: list[tuple[dict[str, Any], str]] = [
        ({"initial_pose": {"x": 1e300, "y": 0.0}}, "initial_pose.x"),
        ({"initial_pose": {"x": 0.0, "y": -1e4 - 1}}, "initial_pose.y"),
        ({"initial_pose": {"x": 0.0, "y": 0.0, "vx": 101.0, "vy": 0.0}}, "initial_pose.vx"),
        ({"area": {"box": [0.0, 0.0, 2e4, 1.0]}}, "area.box"),
        ({"area": {"polygon": ring}}, "at most 64"),
        ({"area": {"polygon": [[0, 0], [1, 0], [1, 1], [0, 0], [0, 1]]}}, "repeats the vertex"),
        ({"area": {"polygon": [[0, 0], [1, 1], [1, 0], [0, 1]]}}, "not a simple polygon"),
        ({"area": {"polygon": [[0, 0], [1e5, 0], [0, 1]]}}, "area.polygon"),
    ]

    async def test(client: httpx.AsyncClient) -> None:
        for body, needle in bad:
            r = await client.post("/sessions", json={"model": KNN8, **body})
            assert r.status_code == 422 and needle in r.json()["detail"], (body, r.text)
        edge = {"initial_pose": {"x": 1e4, "y": -1e4, "vx": 100.0, "vy": -100.0}}
        assert (await client.post("/sessions", json={"model": KNN8, **edge})).status_code == 201
        sid = await _session(client, area={"polygon": ring[:64]})
        r = await client.post("/locate", json={"session_id": sid, **_frame(0, timestamp=0.0)})
        assert r.status_code == 200

    _run(models_dir, test)


def test_csi_values_beyond_float32_are_refused_naming_the_field(models_dir: Path) -> None:
    h = ROUTE[0]
    modulus = np.abs(h).tolist()
    modulus[1][4] = 1e39  # finite as float64, Inf as float32

    async def test(client: httpx.AsyncClient) -> None:
        csi = {"modulus": modulus, "argument": np.angle(h).tolist()}
        for content, ctype in (
            (orjson.dumps({"model": KNN8, "csi": csi}), "application/json"),
            (msgpack.packb({"model": KNN8, "csi": csi}), "application/msgpack"),
        ):
            r = await client.post("/locate", content=content, headers={"content-type": ctype})
            assert r.status_code == 422, r.text
            detail = r.json()["detail"]
            assert "csi.modulus" in detail and "out of float32 range" in detail
            assert "antenna 2, subcarrier 5" in detail

    _run(models_dir, test)


# --- a body limit per route ---------------------------------------------------------------------


def _worst_case_frame_json(n_antennas: int) -> bytes:
    """A polar JSON frame with every value at the longest a float64 prints (17 significant
    digits, a sign and an exponent), with a session, a timestamp and odometry."""
    longest = -1.2345678901234567e-05
    rows = [[longest] * N_SUBCARRIERS for _ in range(n_antennas)]
    odo = {"v": longest, "omega": longest, "v_var": 1.2345678901234567e-05, "omega_var": 1.0}
    return orjson.dumps(
        {
            "session_id": "x" * 200,
            "model": "m" * 200,
            "timestamp": 1234567890.1234567,
            "odometry": odo,
            "csi": {"modulus": [[1.2345678901234567e-05] * N_SUBCARRIERS] * n_antennas,
                    "argument": rows},
        }
    )  # fmt: skip


def test_a_64_antenna_json_frame_fits_the_frame_limit() -> None:
    body = _worst_case_frame_json(N_ANTENNAS)
    assert len(body) > 300_000  # 12,800 numbers of 23-24 characters
    assert len(body) < Settings().max_frame_body_bytes


def test_each_route_has_its_body_limit(models_dir: Path) -> None:
    limits = {"max_frame_body_bytes": 8192, "max_body_bytes": 65536, "max_small_body_bytes": 2048}

    async def streamed(n: int) -> AsyncIterator[bytes]:  # chunked: no Content-Length
        yield b'{"model": "'
        for _ in range(n // 1024):
            yield b"x" * 1024

    async def test(client: httpx.AsyncClient) -> None:
        frame = orjson.dumps({"model": KNN8, **_frame(0)})  # about 30 KB
        r = await client.post("/locate", content=frame)
        assert r.status_code == 413
        assert r.json()["detail"] == "request body over 8192 bytes, the limit of /locate"
        batch = orjson.dumps({"model": KNN8, "frames": [_frame(0)]})
        assert (await client.post("/locate/batch", content=batch)).status_code == 200
        big = await client.post("/locate/batch", content=streamed(70_000))
        assert big.status_code == 413 and "65536 bytes, the limit of /locate/batch" in big.text
        session = {"model": KNN8, "kalman": {"enabled": True}, "area": None}
        assert (await client.post("/sessions", json=session)).status_code == 201
        padded = orjson.dumps({**session, "model": KNN8 + " " * 3000})
        r = await client.post("/sessions", content=padded)
        assert r.status_code == 413 and "2048 bytes, the limit of /sessions" in r.text
        r = await client.post("/sessions", content=streamed(4096))
        assert r.status_code == 413 and "2048 bytes" in r.text

    _run(models_dir, test, **limits)


# --- the frame budget on HTTP -------------------------------------------------------------------


@pytest.mark.parametrize("direct_routes", [True, False])
def test_a_key_over_its_frame_budget_gets_429_and_the_other_keys_frames_pass(
    models_dir: Path, direct_routes: bool
) -> None:
    A, B = {"X-API-Key": "alpha"}, {"X-API-Key": "beta"}
    settings = {
        "api_keys": ["alpha", "beta"],
        "frames_per_s_per_key": 0.001,  # no refill within the test
        "frame_burst_per_key": 4,
        "direct_routes": direct_routes,
    }

    async def test(client: httpx.AsyncClient) -> None:
        sid_a = (await client.post("/sessions", json={"model": KNN8}, headers=A)).json()
        sid_b = (await client.post("/sessions", json={"model": KNN8}, headers=B)).json()
        a, b = sid_a["session_id"], sid_b["session_id"]
        two = [_frame(0, timestamp=0.0), _frame(1, timestamp=0.2)]
        r = await client.post("/locate/batch", json={"session_id": b, "frames": two}, headers=B)
        assert r.status_code == 200  # 2 of B's 4
        r = await client.post(
            "/locate", json={"session_id": b, **_frame(2, timestamp=0.4)}, headers=B
        )
        assert r.status_code == 200  # 3
        odo = {"timestamp": 0.5, "v": 0.5, "omega": 0.0, "v_var": 0.01, "omega_var": 0.01}
        assert (
            await client.post(f"/sessions/{b}/odometry", json=odo, headers=B)
        ).status_code == 200
        late = _frame(3, timestamp=0.6)
        for path, body in (
            ("/locate", {"session_id": b, **late}),
            ("/locate/batch", {"session_id": b, "frames": [late]}),
            (f"/sessions/{b}/odometry", {**odo, "timestamp": 0.7}),
        ):
            refused = await client.post(path, json=body, headers=B)
            assert refused.status_code == 429, refused.text
            assert int(refused.headers["Retry-After"]) >= 1
            assert "frames/s" in refused.json()["detail"]
        for i in range(4):  # A's budget is its own
            ok = await client.post(
                "/locate", json={"session_id": a, **_frame(i, timestamp=0.2 * i)}, headers=A
            )
            assert ok.status_code == 200, ok.text
        info_a = (await client.get(f"/sessions/{a}", headers=A)).json()
        info_b = (await client.get(f"/sessions/{b}", headers=B)).json()
        assert info_a["frames"] == 4
        assert info_b["frames"] == 3 and info_b["last_timestamp"] == 0.5  # the refused did nothing
        metrics = (await client.get("/metrics")).text
        assert 'hynn_refusals_total{reason="frame_rate"} 3.0' in metrics

    _run(models_dir, test, **settings)


def test_openapi_documents_429_with_retry_after() -> None:
    schema = yaml.safe_load((ROOT / "openapi.yaml").read_text())
    for path in ("/locate", "/locate/batch", "/sessions/{session_id}/odometry"):
        refused = schema["paths"][path]["post"]["responses"]["429"]
        assert "Retry-After" in refused["headers"]
    frame = schema["components"]["schemas"]["LocateRequest"]["properties"]["timestamp"]
    assert (
        "10,000,000,000" in frame["description"] and "required in a session" in frame["description"]
    )
    pose = schema["components"]["schemas"]["Pose"]["properties"]["x"]
    assert pose["maximum"] == 1e4 and pose["minimum"] == -1e4
