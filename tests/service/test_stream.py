"""WebSocket ``/stream``: the answers and error texts of binary ``/locate``, in order, batched.

The app runs in process behind Starlette's TestClient (which speaks the WebSocket protocol and
the denial-response extension); the real uvicorn path is covered by the simulator client's tests.
"""

from __future__ import annotations

import struct
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from starlette.testclient import TestClient, WebSocketDenialResponse

from service.api.stream import _Connection, _Message
from service.app import create_app
from service.settings import Settings
from tests.service.conftest import loaded_client
from tests.service.frames import features_bytes, frames_at, straight_route_mm

KNN16 = "ula-16-knn"  # cartesian k-NN bundle: the only 16-antenna model of models_dir
KEY, OTHER = "key-one", "key-two"
ODOMETRY = (0.05, 0.1, 1e-4, 1e-3)


def message(features: bytes, t: float, odometry: tuple[float, ...] | None = None) -> bytes:
    """Header (magic, version 1, flags, reserved, timestamp, odometry) + features: the layout
    docs/api.md documents, written out here so that a change to it fails this test."""
    flags = 0 if odometry is None else 1
    header = struct.pack("<4sBBHd4f", b"HYNS", 1, flags, 0, t, *(odometry or (0.0,) * 4))
    return header + features


def route(n: int = 12) -> list[bytes]:
    """``n`` frames 30 mm apart, cartesian float32 features of 16 antennas."""
    h = frames_at(straight_route_mm((-900.0, 1700.0), (30.0, 0.0), n), 16, seed=3)
    return [features_bytes(f, "cartesian") for f in h]


@pytest.fixture(scope="module")
def client(models_dir: Path) -> Iterator[TestClient]:
    app = create_app(Settings(models=models_dir, intra_op_threads=1, api_keys=[KEY, OTHER]))
    with loaded_client(app, headers={"X-API-Key": KEY}) as c:
        yield c


def new_session(client: TestClient, key: str = KEY, pose: dict[str, float] | None = None) -> str:
    body: dict[str, Any] = {"model": KNN16, "kalman": {"enabled": True, "mode": "tuned"}}
    if pose is not None:
        body["initial_pose"] = pose
    r = client.post("/sessions", json=body, headers={"X-API-Key": key})
    assert r.status_code == 201, r.text
    return str(r.json()["session_id"])


def http_locate(
    client: TestClient, sid: str, body: bytes, t: float, odometry: tuple[float, ...] | None = None
) -> tuple[int, dict[str, Any]]:
    params: dict[str, Any] = {"session_id": sid, "timestamp": repr(t), "layout": "cartesian"}
    if odometry is not None:
        names = ("odom_v", "odom_omega", "odom_v_var", "odom_omega_var")
        params.update({k: repr(float(np.float32(v))) for k, v in zip(names, odometry, strict=True)})
    r = client.post(
        "/locate", content=body, params=params, headers={"content-type": "application/octet-stream"}
    )
    return r.status_code, r.json()


SAME = ("timestamp", "raw", "raw_std", "filtered", "covariance", "accepted", "reinitialised")


def assert_same_answer(ws: dict[str, Any], http: dict[str, Any]) -> None:
    for key in SAME:
        a, b = ws[key], http[key]
        if isinstance(a, dict):
            assert a.keys() == b.keys(), key
            np.testing.assert_allclose([a[k] for k in a], [b[k] for k in a], rtol=1e-9, err_msg=key)
        elif isinstance(a, list):
            np.testing.assert_allclose(a, b, rtol=1e-9, err_msg=key)
        else:
            assert a == b, key


def test_pipelined_frames_answer_in_order_as_http_does(client: TestClient) -> None:
    bodies = route()
    odometry = [ODOMETRY if i % 2 else None for i in range(len(bodies))]
    # a start pose with its heading: the odometry drives the unicycle from the first frame
    start = {"x": -0.9, "y": 1.7, "yaw": 0.0}
    ws_sid, http_sid = new_session(client, pose=start), new_session(client, pose=start)
    with client.websocket_connect(f"/stream?session_id={ws_sid}&layout=cartesian") as ws:
        for i, (body, odo) in enumerate(zip(bodies, odometry, strict=True)):
            ws.send_bytes(message(body, 0.25 * i, odo))  # all sent before any answer is read
        answers = [ws.receive_json() for _ in bodies]
    assert [a["seq"] for a in answers] == list(range(len(bodies)))
    for i, (a, body, odo) in enumerate(zip(answers, bodies, odometry, strict=True)):
        status, expected = http_locate(client, http_sid, body, 0.25 * i, odo)
        assert status == 200, expected
        assert a["session_id"] == ws_sid and a["model_id"] == KNN16 and a["latency_ms"] > 0
        assert_same_answer(a, expected)
    assert "heading" in answers[-1]["filtered"]  # the odometry of the header reached the filter
    assert client.get(f"/sessions/{ws_sid}").json()["frames"] == len(bodies)


def test_bad_frames_get_http_texts_and_the_stream_goes_on(client: TestClient) -> None:
    sid, http_sid = new_session(client), new_session(client)
    good = route(3)
    eight = features_bytes(frames_at(np.array([[-800.0, 1800.0]]), 8)[0], "cartesian")
    nan = np.frombuffer(good[1], dtype="<f4").copy()
    nan[5] = np.nan
    cases: list[tuple[bytes, float]] = [
        (eight, 1.0),  # antenna count of another model
        (nan.tobytes(), 1.0),  # NaN in the features
        (good[1][:-4], 1.0),  # not a whole number of antennas
    ]
    assert http_locate(client, http_sid, good[0], 2.0)[0] == 200
    with client.websocket_connect(f"/stream?session_id={sid}&layout=cartesian") as ws:
        ws.send_bytes(message(good[0], 2.0))
        assert ws.receive_json()["seq"] == 0
        for seq, (body, t) in enumerate(cases, start=1):
            ws.send_bytes(message(body, t))
            answer = ws.receive_json()
            status, expected = http_locate(client, http_sid, body, t)
            assert answer == {"seq": seq, "status": status, "detail": expected["detail"]}
            assert status == 422
        ws.send_bytes(message(good[1], 1.0))  # older than the session's last frame
        status, expected = http_locate(client, http_sid, good[1], 1.0)
        assert status == 409
        assert ws.receive_json() == {"seq": 4, "status": 409, "detail": expected["detail"]}
        ws.send_bytes(b"HYNS")
        short = ws.receive_json()
        assert short["status"] == 422 and "32-byte header" in short["detail"]
        ws.send_bytes(message(good[1], 3.0).replace(b"HYNS", b"HYNX", 1))
        assert "b'HYNS'" in ws.receive_json()["detail"]
        ws.send_bytes(struct.pack("<4sBB", b"HYNS", 1, 2) + message(good[1], 3.0)[6:])
        assert "flags" in ws.receive_json()["detail"]
        ws.send_bytes(message(good[1], 3.0, (0.05, 0.1, -1.0, 1e-3)))  # a negative variance
        assert "odom.v_var" in ws.receive_json()["detail"]
        ws.send_text("hello")
        assert ws.receive_json() == {
            "seq": 9,
            "status": 422,
            "detail": "/stream reads binary messages (header + float32 features)",
        }
        ws.send_bytes(message(good[2], 4.0))  # still serving
        last = ws.receive_json()
        assert last["seq"] == 10 and last["filtered"] is not None


def test_handshake_refused_with_the_http_status(client: TestClient) -> None:
    sid = new_session(client)
    refusals = [
        (f"/stream?session_id={sid}", {"X-API-Key": "wrong"}, 401, "X-API-Key"),
        (f"/stream?session_id={sid}", {"X-API-Key": OTHER}, 403, "another API key"),
        ("/stream?session_id=nope", {}, 404, "unknown session 'nope'"),
        (f"/stream?session_id={sid}&layout=bogus", {}, 422, "layout must be one of"),
    ]
    for url, headers, status, text in refusals:
        with (
            pytest.raises(WebSocketDenialResponse) as refused,
            client.websocket_connect(url, headers=headers),
        ):
            pass
        assert refused.value.status_code == status
        assert text in refused.value.json()["detail"]


def test_stateless_stream_gives_raw_estimates(client: TestClient) -> None:
    body = route(1)[0]
    with client.websocket_connect(f"/stream?model={KNN16}&layout=cartesian") as ws:
        ws.send_bytes(message(body, 0.0))
        answer = ws.receive_json()
    assert answer["filtered"] is None and answer["session_id"] is None
    assert np.isfinite([answer["raw"]["x"], answer["raw"]["y"]]).all()


class _Socket:
    """What :class:`_Connection` sends on, recorded."""

    def __init__(self) -> None:
        self.sent: list[str] = []

    async def send_text(self, text: str) -> None:
        self.sent.append(text)


def test_waiting_frames_are_one_inference_and_errors_stay_per_frame(models_dir: Path) -> None:
    """Frames queued together are located as one batch; a batch refused as a whole (here: an
    out-of-order timestamp) is located frame by frame, so only the bad frame gets the error."""
    import asyncio

    import orjson

    from service.api.locate_schemas import LocateMeta
    from tests.service.conftest import in_process

    bodies = route(6)

    async def go() -> tuple[list[list[dict[str, Any]]], list[tuple[float, float]]]:
        async with in_process(models_dir) as (app, http):
            state = app.state.hynn
            r = await http.post(
                "/sessions", json={"model": KNN16, "kalman": {"enabled": True, "mode": "tuned"}}
            )
            socket = _Socket()
            meta = LocateMeta(session_id=r.json()["session_id"])
            conn = _Connection(socket, state, None, meta, "cartesian")  # type: ignore[arg-type]

            def runs() -> tuple[float, float]:
                get = state.metrics.registry.get_sample_value
                labels = {"model": KNN16}
                return (
                    get("hynn_inference_batch_size_count", labels) or 0.0,
                    get("hynn_inference_batch_size_sum", labels) or 0.0,
                )

            sent, counts = [], [runs()]
            for times in ([0.0, 0.5, 1.0, 1.5, 0.2, 2.0], [3.0, 3.5, 4.0, 4.5, 5.0, 5.5]):
                batch = [
                    _Message(len(socket.sent) + i, time.perf_counter(), message(b, t))
                    for i, (b, t) in enumerate(zip(bodies, times, strict=True))
                ]
                batch.insert(2, _Message(99, time.perf_counter(), b"short"))
                for m in [*batch, None]:
                    conn.queue.put_nowait(m)
                await conn.answer()
                sent.append([orjson.loads(s) for s in socket.sent])
                socket.sent.clear()
                counts.append(runs())
            return sent, counts

    (refused, batched), counts = asyncio.run(go())
    assert [a["seq"] for a in refused] == [0, 1, 99, 2, 3, 4, 5]
    assert [a.get("status") for a in refused] == [None, None, 422, None, None, 409, None]
    assert all(a["filtered"] is not None for a in refused if "status" not in a)
    assert [a["seq"] for a in batched] == [0, 1, 99, 2, 3, 4, 5]
    assert [a.get("status") for a in batched] == [None, None, 422, None, None, None, None]
    # refused: six inferences of one frame (the order check refuses before any inference)
    assert (counts[1][0] - counts[0][0], counts[1][1] - counts[0][1]) == (6, 6)
    # batched: one inference of the six frames that parsed
    assert (counts[2][0] - counts[1][0], counts[2][1] - counts[1][1]) == (1, 6)


def test_a_client_that_leaves_mid_stream_leaves_the_session_usable(client: TestClient) -> None:
    sid = new_session(client)
    bodies = route(8)
    url = f"/stream?session_id={sid}&layout=cartesian"
    with client.websocket_connect(url) as ws:
        for i, body in enumerate(bodies[:6]):
            ws.send_bytes(message(body, 0.25 * i))
        ws.receive_json()  # then leave with answers unread
    with client.websocket_connect(url) as ws:
        ws.send_bytes(message(bodies[7], 10.0))
        answer = ws.receive_json()
    assert answer["seq"] == 0 and answer["filtered"] is not None
    located = client.get(f"/sessions/{sid}").json()["frames"]
    assert 2 <= located <= 7  # the first, maybe those queued before the close, and the last


THIRD = "key-three"


@pytest.fixture
def limited(models_dir: Path) -> Iterator[TestClient]:
    """An app with small /stream limits: a burst of 3 frames and of 8 handshakes per key (and
    almost no refill), one socket per key, two in all."""
    settings = Settings(
        models=models_dir,
        intra_op_threads=1,
        api_keys=[KEY, OTHER, THIRD],
        frames_per_s_per_key=0.001,
        frame_burst_per_key=3,
        max_streams_per_key=1,
        max_streams=2,
        refusal_hold_s=0.3,
        stream_opens_per_s_per_key=0.001,
        stream_open_burst_per_key=8,
    )
    app = create_app(settings)
    with loaded_client(app, headers={"X-API-Key": KEY}) as c:
        yield c


def refusals(client: TestClient, reason: str) -> float:
    app: Any = client.app
    get = app.state.hynn.metrics.registry.get_sample_value
    return float(get("hynn_refusals_total", {"reason": reason}) or 0.0)


def test_frames_over_the_keys_budget_get_429_and_are_not_located(limited: TestClient) -> None:
    mine, theirs = new_session(limited), new_session(limited, OTHER)
    bodies = route(5)
    with limited.websocket_connect(f"/stream?session_id={mine}&layout=cartesian") as ws:
        start = time.monotonic()
        for i, body in enumerate(bodies):
            ws.send_bytes(message(body, 0.25 * i))
        answers = [ws.receive_json() for _ in bodies]
        held = time.monotonic() - start
    assert [a["seq"] for a in answers] == [0, 1, 2, 3, 4]
    assert held >= 2 * 0.3  # each refusal held the key's socket before its answer
    assert [a.get("status") for a in answers] == [None, None, None, 429, 429]
    assert "frames/s" in answers[3]["detail"]
    assert limited.get(f"/sessions/{mine}").json()["frames"] == 3  # refused: never located
    assert refusals(limited, "frame_rate") == 2
    url = f"/stream?session_id={theirs}&layout=cartesian"  # the other key's budget is its own
    with limited.websocket_connect(url, headers={"X-API-Key": OTHER}) as ws:
        ws.send_bytes(message(bodies[0], 0.0))
        answer = ws.receive_json()
    assert "status" not in answer and answer["filtered"] is not None


def test_open_sockets_are_capped_per_key_and_in_all(limited: TestClient) -> None:
    url = f"/stream?model={KNN16}&layout=cartesian"
    body = route(1)[0]

    def refused(key: str) -> WebSocketDenialResponse:
        with (
            pytest.raises(WebSocketDenialResponse) as denial,
            limited.websocket_connect(url, headers={"X-API-Key": key}),
        ):
            pass
        return denial.value

    with limited.websocket_connect(url) as first:
        again = refused(KEY)
        assert again.status_code == 429 and "already has 1 open streams" in again.json()["detail"]
        assert again.headers["retry-after"] == "5"
        with limited.websocket_connect(url, headers={"X-API-Key": OTHER}) as other:
            full = refused(THIRD)
            assert full.status_code == 503 and "2 open streams" in full.json()["detail"]
            other.send_bytes(message(body, 0.0))  # both open sockets still serve
            assert other.receive_json()["seq"] == 0
        first.send_bytes(message(body, 0.0))
        assert first.receive_json()["seq"] == 0
    assert refusals(limited, "streams_per_key") == 1 and refusals(limited, "streams") == 1
    with limited.websocket_connect(url, headers={"X-API-Key": THIRD}) as third:  # released
        third.send_bytes(message(body, 0.0))
        assert third.receive_json()["seq"] == 0
    app: Any = limited.app
    assert app.state.hynn.streams.count == 0


def test_a_key_reconnecting_in_a_loop_is_refused_at_the_handshake(limited: TestClient) -> None:
    url = f"/stream?model={KNN16}&layout=cartesian"
    body = route(1)[0]
    for _ in range(8):  # the burst: each socket opened and closed at once
        with limited.websocket_connect(url):
            pass
    start = time.monotonic()
    with (
        pytest.raises(WebSocketDenialResponse) as denial,
        limited.websocket_connect(url),
    ):
        pass
    assert time.monotonic() - start >= 0.3  # held, as the frames' refusals are
    assert denial.value.status_code == 429
    assert "stream opens/s" in denial.value.json()["detail"]
    assert int(denial.value.headers["retry-after"]) >= 1
    assert refusals(limited, "stream_rate") == 1
    with limited.websocket_connect(url, headers={"X-API-Key": OTHER}) as other:  # its own
        other.send_bytes(message(body, 0.0))
        assert other.receive_json()["seq"] == 0
