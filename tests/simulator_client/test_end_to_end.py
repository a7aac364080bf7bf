"""End to end on loopback: a tiny trained bundle, the real service (``hynn serve``) in a
subprocess, and our HTTP client, CLI and report on top. Nothing of ``service`` is imported."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from csi import paper
from csi.store import CsiStore
from hynn.cli import main
from simulator_client.client import KalmanSpec, LocateClient
from simulator_client.messages import ServiceError
from simulator_client.records import RunKey, read_frames_csv
from tests.simulator_client.live_service import serve

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def service_url(tiny_store: CsiStore, tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """``hynn serve`` on a free loopback port with one tiny 8-antenna bundle (2 epochs)."""
    train = pytest.importorskip("model_export.pipeline")
    models = tmp_path_factory.mktemp("models")
    train.train_bundle(tiny_store, 8, models, profile="tiny", epochs=2, progress=False, int8=False)
    yield from serve(models)


def test_simulate_writes_frames_report_and_plots(
    service_url: str, tiny_store: CsiStore, tmp_path: Path
) -> None:
    out = tmp_path / "results"
    argv = ["simulate", "--url", service_url, "--cases", "TC1", "TC3", "--antennas", "8"]
    argv += ["--noise", "none", "high", "--rate", "2", "--store", str(tiny_store.path)]
    argv += ["--out", str(out)]
    assert main(argv) == 0
    records = read_frames_csv(out / "frames.csv")
    assert len(records) == 2 * 2 * 3  # cases x noise x Kalman options
    by_key = {r.key: r for r in records}
    for r in records:
        assert len(r.t_s) == {"TC1": 48, "TC3": 80}[r.key.case]  # 2 frames/s for 24 s / 40 s
        assert (np.diff(r.t_s) > 0).all()
        assert np.isfinite(r.raw_xy_m).all() and (r.server_latency_ms > 0).all()
        assert (r.round_trip_ms >= r.server_latency_ms).all()
        if r.key.kalman == "off":
            assert np.isnan(r.filtered_xy_m).all() and (r.accepted == -1).all()
        else:
            assert np.isfinite(r.filtered_xy_m).all() and (r.accepted >= 0).all()
        # Every Kalman option saw the very same frames: the raw estimates agree.
        same = by_key[RunKey(r.key.case, r.key.noise, 8, "off")]
        np.testing.assert_allclose(r.raw_xy_m, same.raw_xy_m, atol=1e-4)
        np.testing.assert_allclose(r.true_xy_m, same.true_xy_m)
    tc3 = by_key[RunKey("TC3", "none", 8, "tuned")]
    assert tc3.kidnap_t_s == 20.0
    report = (out / "report.md").read_text()
    tc1_raw_8 = paper.ROUTE_MEAN_ERROR_MM["TC1"][("none", False)][0]
    tc3_raw_8 = paper.ROUTE_MEAN_ERROR_MM["TC3"][("none", False)][0]
    for text in ("Experiment 1 (TC1)", "Experiment 3 (TC3)", "Recovery time"):
        assert text in report
    for figure in (tc1_raw_8, tc3_raw_8):  # the paper's figures stand beside ours
        assert f"{figure:.2f}" in report
    assert "SYNTHETIC" in report and "never the paper's" in report
    for name in ("route_TC1.png", "route_TC3.png", "error_TC1.png", "latency.png"):
        assert (out / name).stat().st_size > 10_000
        assert f"]({name})" in report


def test_simulate_with_odometry_adds_its_rows_on_the_same_frames(
    service_url: str, tiny_store: CsiStore, tmp_path: Path
) -> None:
    out = tmp_path / "results"
    argv = ["simulate", "--url", service_url, "--cases", "TC3", "--antennas", "8"]
    argv += ["--noise", "none", "--rate", "2", "--store", str(tiny_store.path)]
    argv += ["--odometry", "on", "off", "--encoding", "json", "--out", str(out)]
    assert main(argv) == 0
    by_key = {r.key: r for r in read_frames_csv(out / "frames.csv")}
    kalman = {k.kalman for k in by_key}
    assert kalman == {"off", "paper", "tuned", "tuned+odometry"}
    with_odometry = by_key[RunKey("TC3", "none", 8, "tuned+odometry")]
    raw = by_key[RunKey("TC3", "none", 8, "off")]
    assert with_odometry.odometry and not raw.odometry
    assert len(with_odometry.t_s) == 80  # the frames only: odometry went in between
    np.testing.assert_allclose(with_odometry.raw_xy_m, raw.raw_xy_m, atol=1e-4)
    assert np.isfinite(with_odometry.filtered_xy_m).all()
    # the arena is the session's area: every filtered position lies on its floor
    x, y = with_odometry.filtered_xy_m.T
    assert ((x >= -1.437) & (x <= -0.187) & (y >= 2.779) & (y <= 4.029)).all()
    report = (out / "report.md").read_text()
    assert "| none | tuned + odometry |" in report
    assert "with odometry at or below 0.5 x the raw error" in report
    # the filter's wheel scale reaches the report, beside the simulator's 20 / 20.5 mm
    assert "at the end of each of 1 runs (the simulator's: 0.976" in report


def test_route_then_replay(
    service_url: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    csv = tmp_path / "tc1.csv"
    assert (
        main(["route", "--case", "TC1", "--antennas", "8", "--rate", "1", "--out", str(csv)]) == 0
    )
    replayed = tmp_path / "replayed.csv"
    argv = [
        "replay",
        "--csv",
        str(csv),
        "--url",
        service_url,
        "--rate",
        "1",
        "--out",
        str(replayed),
    ]
    assert main(argv) == 0
    out = capsys.readouterr().out
    assert "raw error:" in out
    assert "fixes' fit:     misfit in " in out  # the session's own verdict (24 fixes: one)
    (record,) = read_frames_csv(replayed)
    assert len(record.t_s) == 24
    np.testing.assert_allclose(record.t_s, np.arange(24.0))


def test_json_and_binary_bodies_agree(service_url: str, tiny_store: CsiStore) -> None:
    # A frame without an argument of exactly +-pi: the quantised store has many (imag = +-0),
    # and modulus * exp(j argument) can land on the other branch, a 2 pi change of one feature.
    features = tiny_store.features(np.arange(200), 8)
    clean = np.flatnonzero((np.abs(features[:, 1::2]) < np.float32(np.pi)).all(axis=1))
    frame = features[clean[0]]
    with (
        LocateClient(service_url, encoding="binary") as b,
        LocateClient(service_url, encoding="json") as j,
    ):
        raw_b = b.locate(frame, 0.0).raw_xy
        raw_j = j.locate(frame, 0.0).raw_xy
    assert raw_b == pytest.approx(raw_j, abs=1e-5)


def test_service_errors_reach_the_caller(service_url: str, tiny_store: CsiStore) -> None:
    with LocateClient(service_url) as client:
        with pytest.raises(ServiceError) as wrong:
            client.locate(tiny_store.features(np.array([0]), 16)[0], 0.0)
        assert wrong.value.status == 422 and "antennas" in wrong.value.detail
        sid = client.create_session(8, KalmanSpec.named("tuned"))
        client.locate(tiny_store.features(np.array([0]), 8)[0], 5.0, sid)
        with pytest.raises(ServiceError) as late:
            client.locate(tiny_store.features(np.array([1]), 8)[0], 4.0, sid)
        assert late.value.status == 409
        assert client.session(sid)["frames"] == 1
        client.delete_session(sid)
        with pytest.raises(ServiceError) as gone:
            client.session(sid)
        assert gone.value.status == 404
    assert main(["replay", "--csv", "/no/such.csv", "--url", service_url]) == 2


def test_simulate_with_blockage_adds_its_blocked_rows(
    service_url: str, tiny_store: CsiStore, tmp_path: Path
) -> None:
    out = tmp_path / "results"
    argv = ["simulate", "--url", service_url, "--cases", "TC1", "TC2", "--antennas", "8"]
    argv += ["--noise", "none", "--rate", "2", "--kalman", "off", "tuned"]
    argv += ["--blockage", "none", "person", "cabinet", "--out", str(out)]
    assert main(argv) == 0
    by_key = {r.key: r for r in read_frames_csv(out / "frames.csv")}
    cells = {(k.case, k.blockage) for k in by_key}
    assert cells == {("TC1", "none"), ("TC1", "person"), ("TC2", "none")} | {
        ("TC2", "person"),
        ("TC2", "cabinet"),
    }
    plain, person = (by_key[RunKey("TC1", "none", 8, "off", b)] for b in ("none", "person"))
    assert plain.blocked is None and person.blocked is not None and person.blocked.any()
    away = np.abs(person.t_s - 12.0) > 3.0  # the person is in the room from 9 s to 15 s
    np.testing.assert_allclose(person.raw_xy_m[away], plain.raw_xy_m[away], atol=1e-4)
    report = (out / "report.md").read_text()
    assert "| blocked: person | none | tuned |" in report
    assert "### Blocked by the cabinet" in report and "| TC2 | none | 8 |" in report
