"""The WebSocket transport and the recordings end to end: ``hynn serve`` (uvicorn) in a
subprocess with a k-NN bundle, our client and CLI on top. Nothing of ``service`` is imported."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from csi.store import CsiStore
from hynn.cli import main
from simulator_client.client import KalmanSpec, LocateClient
from simulator_client.messages import ServiceError
from simulator_client.records import RunKey, read_frames_csv
from simulator_client.route import simulate
from tests.simulator_client.live_service import serve
from tests.simulator_client.test_recording import read_back

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def service_url(tiny_store: CsiStore, tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """``hynn serve`` on a free loopback port with one 8-antenna k-NN bundle (no training)."""
    from tests.service.bundles import write_knn_bundle

    models = tmp_path_factory.mktemp("models")
    write_knn_bundle(tiny_store, 8, models / "ula-8-knn", layout="polar")
    yield from serve(models)


def test_pipelined_stream_answers_in_order_and_survives_a_bad_frame(
    service_url: str, tiny_store: CsiStore
) -> None:
    features = tiny_store.features(slice(0, 6), 8, "polar").astype(np.float32)
    with LocateClient(service_url, protocol="ws") as client:
        with pytest.raises(ServiceError) as refused:
            client.stream("no-such-session")
        assert refused.value.status == 404 and "unknown session" in refused.value.detail
        sid = client.create_session(8, KalmanSpec.named("tuned"))
        with client.stream(sid) as stream:
            for i, f in enumerate(features):
                stream.send(f, 0.2 * i)
            answers = [stream.receive() for _ in features]
            assert [a["seq"] for a in answers] == list(range(len(features)))
            assert [a["timestamp"] for a in answers] == pytest.approx(0.2 * np.arange(6))
            stream.send(np.zeros(16 * 200, dtype=np.float32), 5.0)  # 16 antennas: wrong model
            with pytest.raises(ServiceError) as bad:
                stream.receive()
            assert bad.value.status == 422 and "needs 8" in bad.value.detail
            stream.send(features[0], 5.0)
            assert stream.receive()["seq"] == 7
        assert client.session(sid)["frames"] == 7


def test_simulate_over_ws_matches_http_and_records_every_message(
    service_url: str, tiny_store: CsiStore, tmp_path: Path
) -> None:
    """One TC3 run per Kalman option over each transport: the same answers, and an MCAP whose
    every message decodes, with a message per frame and per odometry step."""
    argv = ["simulate", "--url", service_url, "--cases", "TC3", "--antennas", "8"]
    argv += ["--noise", "none", "--rate", "2", "--kalman", "off", "tuned", "--odometry", "on"]
    argv += ["off", "--store", str(tiny_store.path)]
    runs = {}
    for transport in ("http", "ws"):
        out = tmp_path / transport
        mcap = out / "tc3.mcap"
        assert main([*argv, "--transport", transport, "--out", str(out), "--mcap", str(mcap)]) == 0
        runs[transport] = {r.key: r for r in read_frames_csv(out / "frames.csv")}
    assert runs["http"].keys() == runs["ws"].keys()
    for key, http in runs["http"].items():
        ws = runs["ws"][key]
        np.testing.assert_allclose(ws.raw_xy_m, http.raw_xy_m, atol=1e-6)
        np.testing.assert_allclose(ws.filtered_xy_m, http.filtered_xy_m, atol=1e-6)
        np.testing.assert_array_equal(ws.accepted, http.accepted)
    topics = read_back(mcap)
    records = runs["ws"]
    for kalman in ("off", "tuned", "tuned+odometry"):
        record = records[RunKey("TC3", "none", 8, kalman)]
        ns = f"/tc3_none_a8_{kalman.replace('+', '_')}/epuck2"
        assert len(record.t_s) == 80  # 2 frames/s for 40 s
        names = ["ground_truth", "csi_fix"] + ([] if kalman == "off" else ["pose"])
        for name in names:
            messages = topics.pop(f"{ns}/{name}")
            stamps = [m.header.stamp.sec + m.header.stamp.nanosec * 1e-9 for _, _, m, _ in messages]
            np.testing.assert_allclose(stamps, record.t_s, atol=1e-9)
            xy = [(m.pose.pose.position.x, m.pose.pose.position.y) for _, _, m, _ in messages]
            which = {"ground_truth": "true", "csi_fix": "raw", "pose": "filtered"}[name]
            np.testing.assert_allclose(xy, getattr(record, f"{which}_xy_m"), atol=1e-6)
            cov = np.array(
                [np.reshape(m.pose.covariance, (6, 6))[:2, :2] for _, _, m, _ in messages]
            )
            if name == "ground_truth":
                assert not cov.any()
            else:  # the k-NN bundle has no std: the fix has its validation covariance
                assert (cov[:, 0, 0] > 0).all() and (cov[:, 1, 1] > 0).all()
                np.testing.assert_allclose(cov, cov.transpose(0, 2, 1))
        if kalman == "tuned+odometry":
            odom = topics.pop(f"{ns}/odom")
            assert len(odom) == len(simulate("TC3"))  # one twist per simulator step
            assert all(m.child_frame_id == f"{ns[1:-7]}/base_link" for _, _, m, _ in odom)
    ((_, _, tf, _),) = topics.pop("/tf_static")  # the odometry run's odom frame in map
    (transform,) = tf.transforms
    start = records[RunKey("TC3", "none", 8, "tuned+odometry")].true_xy_m[0]
    np.testing.assert_allclose(
        [transform.transform.translation.x, transform.transform.translation.y], start
    )
    assert not topics  # nothing else in the file


def test_replay_over_ws_writes_one_robot(service_url: str, tmp_path: Path) -> None:
    csv, mcap = tmp_path / "tc1.csv", tmp_path / "tc1.mcap"
    assert (
        main(["route", "--case", "TC1", "--antennas", "8", "--rate", "1", "--out", str(csv)]) == 0
    )
    argv = ["replay", "--csv", str(csv), "--url", service_url, "--transport", "ws"]
    assert main([*argv, "--mcap", str(mcap)]) == 0
    counts = {topic: len(m) for topic, m in read_back(mcap).items()}
    assert counts == {f"/epuck2/{name}": 24 for name in ("ground_truth", "csi_fix", "pose")}


def test_loadtest_compares_the_transports_round_by_round(service_url: str, tmp_path: Path) -> None:
    import json

    argv = ["loadtest", "--url", service_url, "--antennas", "8", "--transports", "http", "ws"]
    argv += ["--robots", "2", "--depth", "1", "3", "--rounds", "2", "--duration", "0.5"]
    assert main([*argv, "--out", str(tmp_path)]) == 0
    points = json.loads((tmp_path / "loadtest.json").read_text())["points"]
    legs = [(p["encoding"], p["summary"]["depth"], p["summary"]["round"]) for p in points]
    assert legs == [(t, d, r) for r in (0, 1) for t, d in (("http", 1), ("ws", 1), ("ws", 3))]
    for p in points:
        s = p["summary"]
        assert s["errors"] == 0 and s["completed"] > 0 and s["concurrency"] == 2
    table = (tmp_path / "loadtest.md").read_text()
    assert "| WS / HTTP |" in table
    assert "\n| 8 | 2 | 1 |" in table and "\n| 8 | 2 | 3 |" in table


def test_loadtest_measures_each_session_mode_in_every_round(
    service_url: str, tmp_path: Path
) -> None:
    import json

    argv = ["loadtest", "--url", service_url, "--antennas", "8", "--transports", "http"]
    argv += ["--robots", "2", "--rounds", "2", "--duration", "0.5", "--session-modes", "tuned"]
    assert main([*argv, "mcl", "--out", str(tmp_path)]) == 0
    points = json.loads((tmp_path / "loadtest.json").read_text())["points"]
    labels = [(p["config"], p["summary"]["round"]) for p in points]
    assert labels == [(c, r) for r in (0, 1) for c in ("as-running", "as-running mcl")], labels
    assert all(p["summary"]["errors"] == 0 and p["summary"]["completed"] > 0 for p in points)
