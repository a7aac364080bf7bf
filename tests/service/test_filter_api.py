"""The tracking API: odometry in every body format, odometry-only updates, a session's area,
a pose with a heading, and the 4xx of bad values."""

from __future__ import annotations

import httpx
import msgpack
import numpy as np
import pytest

from service.store.records import TRAIL_FIELDS, TRAIL_FLAGS
from service.tracking.area import Area
from service.tracking.config import KalmanConfig
from service.tracking.filter import TrackFilter
from service.tracking.state import Odometry
from tests.service.conftest import Server, events
from tests.service.frames import csi_json, features_bytes, frames_at, locate_msgpack

KNN16 = "ula-16-knn"
TWIST = {"v": 0.06, "omega": 0.1, "v_var": 1e-6, "omega_var": 1e-4}


@pytest.fixture(scope="module")
def client(server: Server) -> httpx.Client:
    with server.client() as c:
        yield c  # type: ignore[misc]


def _session(client: httpx.Client, **body: object) -> str:
    r = client.post("/sessions", json={"model": KNN16, **body})
    assert r.status_code == 201, r.text
    return str(r.json()["session_id"])


def _frames(n: int) -> np.ndarray:
    route = np.stack([-1000.0 + 6.0 * np.arange(n), 3500.0 + 0.0 * np.arange(n)], axis=1)
    return frames_at(route, 16, seed=3)


def test_the_three_body_formats_carry_odometry_to_the_same_filter(client: httpx.Client) -> None:
    h = _frames(9)
    pose = {"x": -1.0, "y": 3.5, "yaw": 0.0}
    sids = [_session(client, initial_pose=pose) for _ in range(3)]
    answers: list[list[dict[str, object]]] = [[], [], []]
    for i, frame in enumerate(h):
        t = 0.1 * (i + 1)
        bodies = [
            client.post(
                "/locate",
                json={
                    "session_id": sids[0],
                    "timestamp": t,
                    "csi": csi_json(frame),
                    "odometry": TWIST,
                },
            ),  # fmt: skip
            client.post(
                "/locate",
                content=locate_msgpack(frame, session_id=sids[1], timestamp=t, odometry=TWIST),
                headers={"content-type": "application/msgpack"},
            ),
            client.post(
                "/locate",
                params={"session_id": sids[2], "timestamp": t}
                | {f"odom_{k}": v for k, v in TWIST.items()},
                content=features_bytes(frame),
                headers={"content-type": "application/octet-stream"},
            ),
        ]
        for out, r in zip(answers, bodies, strict=True):
            assert r.status_code == 200, r.text
            out.append(r.json())
    for a, b in zip(answers[0], answers[1], strict=True):  # msgpack CSI is float32: close
        assert a["filtered"]["heading"] == pytest.approx(b["filtered"]["heading"], abs=1e-6)
    raw = np.array([[r["raw"]["x"], r["raw"]["y"]] for r in answers[2]])
    # the service's filter is exactly service.tracking.filter on the raw estimates with that
    # odometry
    r_mm2 = next(m for m in client.get("/models").json() if m["model_id"] == KNN16)[
        "validation_error_covariance_mm2"
    ]
    f = TrackFilter(KalmanConfig(), np.array(r_mm2) / 1e6)
    f.set_pose([-1.0, 3.5], heading=0.0)
    twist = Odometry(**TWIST)
    for i, (z, got) in enumerate(zip(raw, answers[2], strict=True)):
        step = f.step(z, 0.1 * (i + 1), twist)
        assert got["filtered"]["x"] == pytest.approx(step.x[0], abs=1e-9)
        assert got["filtered"]["heading"] == pytest.approx(step.heading, abs=1e-9)
        assert got["filtered"]["wheel_scale"] == pytest.approx(step.wheel_scale, abs=1e-12)
    info = client.get(f"/sessions/{sids[2]}").json()
    assert info["state"]["heading"] == pytest.approx(answers[2][-1]["filtered"]["heading"])
    assert info["state"]["wheel_scale"] == answers[2][-1]["filtered"]["wheel_scale"]
    assert step.wheel_scale is not None and step.wheel_scale != 1.0  # the fixes moved it


def test_odometry_only_updates_move_the_pose_between_frames(client: httpx.Client) -> None:
    sid = _session(client, initial_pose={"x": -1.0, "y": 3.5, "yaw": np.pi / 2})
    r = client.post(f"/sessions/{sid}/odometry", json={"timestamp": 0.0, **TWIST, "omega": 0.0})
    assert r.status_code == 200, r.text  # the pose's time: the session's clock starts here
    r = client.post(f"/sessions/{sid}/odometry", json={"timestamp": 1.0, **TWIST, "omega": 0.0})
    assert r.status_code == 200, r.text
    body = r.json()
    # a second at 6 cm/s towards +y (the heading), no CSI needed
    assert body["filtered"]["y"] == pytest.approx(3.56, abs=1e-3)
    assert body["filtered"]["x"] == pytest.approx(-1.0, abs=1e-3)
    assert body["filtered"]["heading"] == pytest.approx(np.pi / 2, abs=1e-3)
    late = client.post(f"/sessions/{sid}/odometry", json={"timestamp": 0.5, **TWIST})
    assert late.status_code == 409 and "older" in late.json()["detail"]
    fresh = _session(client)  # no pose and no frame yet: odometry alone cannot place it
    r = client.post(f"/sessions/{fresh}/odometry", json={"timestamp": 0.0, **TWIST})
    assert r.status_code == 409 and "no position" in r.json()["detail"]
    off = _session(client, kalman={"enabled": False})
    r = client.post(f"/sessions/{off}/odometry", json={"timestamp": 0.0, **TWIST})
    assert r.status_code == 200 and r.json()["filtered"] is None


def test_a_sessions_area_keeps_filtered_positions_inside(client: httpx.Client) -> None:
    area = Area.box(-1.2, 3.3, -0.9, 3.45)  # the frames are at y = 3.5, outside
    sid = _session(client, area={"box": [-1.2, 3.3, -0.9, 3.45]})
    for i, frame in enumerate(_frames(6)):
        r = client.post(
            "/locate",
            json={"session_id": sid, "timestamp": 0.25 * i, "csi": csi_json(frame)},
        )
        assert r.status_code == 200, r.text
        got = r.json()["filtered"]
        assert area.contains(got["x"], got["y"]), got
    poly = _session(client, area={"polygon": [[-1.4, 2.8], [-0.2, 2.8], [-0.8, 4.0]]})
    assert client.get(f"/sessions/{poly}").status_code == 200


@pytest.mark.parametrize(
    "body",
    [
        {"area": {"box": [0, 0, -1, 1]}},  # min > max
        {"area": {"polygon": [[0, 0], [1, 1], [2, 2]]}},  # no surface
        {"area": {"box": [0, 0, 1, 1], "polygon": [[0, 0], [1, 0], [0, 1]]}},  # both
        {"area": {}},
        {"initial_pose": {"x": 0.0, "y": 0.0, "yaw": "north"}},
    ],
)
def test_bad_sessions_are_422(client: httpx.Client, body: dict[str, object]) -> None:
    r = client.post("/sessions", json={"model": KNN16, **body})
    assert r.status_code == 422, r.text
    assert r.json()["detail"]


@pytest.mark.parametrize(
    "twist",
    [
        {**TWIST, "v_var": 0.0},
        {**TWIST, "omega_var": -1.0},
        {**TWIST, "v": 1e9},
        {k: v for k, v in TWIST.items() if k != "omega"},
        {**TWIST, "spin": 1.0},
    ],
)
def test_bad_odometry_is_422_in_every_format(client: httpx.Client, twist: dict[str, float]) -> None:
    sid = _session(client)
    frame = _frames(1)[0]
    r = client.post(f"/sessions/{sid}/odometry", json={"timestamp": 0.0, **twist})
    assert r.status_code == 422, r.text
    r = client.post(
        "/locate",
        json={"session_id": sid, "timestamp": 0.0, "csi": csi_json(frame), "odometry": twist},
    )
    assert r.status_code == 422 and "odometry" in r.json()["detail"], r.text
    r = client.post(
        "/locate",
        params={"session_id": sid, "timestamp": 0.0} | {f"odom_{k}": v for k, v in twist.items()},
        content=features_bytes(frame),
        headers={"content-type": "application/octet-stream"},
    )
    if set(twist) == set(TWIST):  # the query ignores unknown names, as for every parameter
        assert r.status_code == 422 and "odom" in r.json()["detail"], r.text


def test_batch_frames_carry_their_own_odometry(client: httpx.Client) -> None:
    sid = _session(client, initial_pose={"x": -1.0, "y": 3.5, "yaw": 0.0})
    frames = [
        {"timestamp": 0.1 * (i + 1), "csi": csi_json(f), "odometry": TWIST}
        for i, f in enumerate(_frames(4))
    ]
    r = client.post("/locate/batch", json={"session_id": sid, "frames": frames})
    assert r.status_code == 200, r.text
    assert all("heading" in x["filtered"] for x in r.json()["results"])
    packed = msgpack.packb({"session_id": sid, "frames": frames[:1]})
    r = client.post(
        "/locate/batch", content=packed, headers={"content-type": "application/msgpack"}
    )
    assert r.status_code == 409  # older than the batch before: the order rule holds


def test_reset_with_a_heading(client: httpx.Client) -> None:
    sid = _session(client)
    r = client.post(f"/sessions/{sid}/reset", json={"pose": {"x": -1.0, "y": 3.0, "yaw": 1.0}})
    assert r.status_code == 200, r.text
    assert r.json()["state"]["heading"] == pytest.approx(1.0)


def test_a_relocalisation_at_two_agreeing_outliers_is_taken_back(client: httpx.Client) -> None:
    """Two frames from 1 m away (fixes that err alike: the k-NN bundle puts both 0.7 m off)
    re-localise a session with odometry; the frames that follow come from the robot's place
    again, and one answer says the filter went back to the track it left."""
    n = 40
    route = np.stack([-1000.0 + 6.0 * np.arange(n), 3500.0 + 0.0 * np.arange(n)], axis=1)
    seen = route.copy()
    seen[20:22] += [800.0, -600.0]
    sid = _session(client, initial_pose={"x": -1.0, "y": 3.5, "yaw": 0.0})
    twist = {"v": 0.06, "omega": 0.0, "v_var": 1e-6, "omega_var": 1e-4}
    answers = []
    for i, frame in enumerate(frames_at(seen, 16, seed=3)):
        body = {"session_id": sid, "timestamp": 0.1 * (i + 1), "csi": csi_json(frame)}
        r = client.post("/locate", json={**body, "odometry": twist})
        assert r.status_code == 200, r.text
        answers.append(r.json())
    reinit = [i for i, a in enumerate(answers) if a["reinitialised"]]
    reverted = [i for i, a in enumerate(answers) if a["reverted"]]
    assert len(reinit) == 1 and 20 <= reinit[0] <= 21, reinit
    assert len(reverted) == 1 and reinit[0] < reverted[0] <= reinit[0] + 8, reverted
    last = answers[-1]["filtered"]
    assert np.hypot(last["x"] - route[-1, 0] / 1000, last["y"] - route[-1, 1] / 1000) < 0.05
    # the live map's feed: the session counts it, and its trail flags that frame alone
    with client.stream("GET", "/live", params={"interval": 0.05}) as response:
        update = next(data for name, data in events(response) if name == "update")
    (mine,) = [s for s in update["sessions"] if s["session_id"] == sid]
    assert mine["reverts"] == 1 and mine["relocalisations"] == 1
    col = {f: i for i, f in enumerate(TRAIL_FIELDS)}
    flagged = [r[col["seq"]] for r in mine["rows"] if r[col["flags"]] & TRAIL_FLAGS["reverted"]]
    assert flagged == [reverted[0] + 1]


def test_answers_tell_whether_the_fixes_fit_and_metrics_count_the_misfits(
    client: httpx.Client,
) -> None:
    smooth, scattered = _session(client), _session(client)
    rng = np.random.default_rng(5)
    # frames 0.6 m apart at random, as if from a model 10 times worse than it states
    jumps = np.array([-1000.0, 3500.0]) + rng.uniform(-600.0, 600.0, (14, 2))
    answers: dict[str, list[dict[str, object]]] = {smooth: [], scattered: []}
    for sid, frames in ((smooth, _frames(14)), (scattered, frames_at(jumps, 16, seed=4))):
        for i, frame in enumerate(frames):
            body = {"session_id": sid, "timestamp": 0.2 * (i + 1), "csi": csi_json(frame)}
            answers[sid].append(client.post("/locate", json=body).json())
    assert answers[smooth][0]["fixes_outside"] is None and answers[smooth][0]["misfit"] is None
    assert answers[smooth][-1]["misfit"] is False
    assert answers[scattered][-1]["misfit"] is True
    assert float(answers[scattered][-1]["fixes_outside"]) > 0.5  # type: ignore[arg-type]
    info = client.get(f"/sessions/{scattered}").json()
    assert info["misfit"] is True and info["fixes_outside"] > 0.5
    metrics = client.get("/metrics").text
    line = next(ln for ln in metrics.splitlines() if ln.startswith("hynn_misfit_frames_total{"))
    assert float(line.split()[-1]) >= 1
    # every accepted fix's NIS, and the model's calibration over its latest ones
    assert any(
        ln.startswith('hynn_fix_nis_count{model="ula-16-knn"}') for ln in metrics.split("\n")
    )
    (knn,) = (m for m in client.get("/models").json() if m["model_id"] == "ula-16-knn")
    series = (
        f'hynn_model_calibration{{figure="mean_nis",model="ula-16-knn",version="{knn["version"]}"}}'
    )
    assert series in metrics
    assert knn["live_calibration"]["fixes"] >= 1 and knn["live_calibration"]["mean_nis"] > 0


def test_an_mcl_session_answers_with_its_cloud_and_a_tuned_one_without(
    client: httpx.Client,
) -> None:
    """The mode reaches the session through the API: an ``mcl`` answer carries 64 points of
    its particle cloud near the filtered position, a retried frame the same answer, and a
    ``tuned`` answer no cloud."""
    h = _frames(6)
    mcl = _session(client, kalman={"mode": "mcl"})
    tuned = _session(client)
    for i, frame in enumerate(h):
        body = {"timestamp": 0.2 * (i + 1), "csi": csi_json(frame)}
        a = client.post("/locate", json={"session_id": mcl, **body})
        b = client.post("/locate", json={"session_id": tuned, **body})
        assert a.status_code == b.status_code == 200, (a.text, b.text)
    again = client.post("/locate", json={"session_id": mcl, **body})
    assert again.json()["filtered"] == a.json()["filtered"]
    filtered = a.json()["filtered"]
    cloud = np.asarray(filtered["cloud"])
    assert cloud.shape == (64, 2)
    assert np.linalg.norm(cloud.mean(axis=0) - [filtered["x"], filtered["y"]]) < 0.2
    assert "cloud" not in b.json()["filtered"]
    assert client.get(f"/sessions/{mcl}").json()["kalman"]["mode"] == "mcl"
