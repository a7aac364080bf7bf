"""Metrics: remembered label children count into the exposition like prometheus_client's."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
from prometheus_client import generate_latest

from service.observability import Metrics
from service.replica import MULTIPROC_ENV, ReplicaFolder


def test_child_is_the_labelled_metric_and_counts_into_the_exposition() -> None:
    metrics = Metrics()
    child = metrics.child(metrics.frames, "ula-8")
    assert child is metrics.frames.labels("ula-8")
    assert metrics.child(metrics.frames, "ula-8") is child
    child.inc(3)
    metrics.child(metrics.frames, "ula-64").inc()
    text = generate_latest(metrics.registry).decode()
    assert 'hynn_frames_total{model="ula-8"} 3.0' in text
    assert 'hynn_frames_total{model="ula-64"} 1.0' in text


def test_children_of_different_metrics_with_the_same_labels_are_apart() -> None:
    metrics = Metrics()
    metrics.child(metrics.frames, "m").inc(2)
    metrics.child(metrics.rejected, "m").inc()
    text = generate_latest(metrics.registry).decode()
    assert 'hynn_frames_total{model="m"} 2.0' in text
    assert 'hynn_measurements_rejected_total{model="m"} 1.0' in text


def test_a_model_versions_calibration_covers_its_latest_accepted_fixes() -> None:
    from service.observability import CALIBRATION_WINDOW

    m = Metrics()
    get = m.registry.get_sample_value
    v1 = {"model": "ula-8", "version": "v1"}
    m.observe_fixes("ula-8", "v1", [])  # nothing accepted: nothing to say yet
    assert get("hynn_model_calibration", {**v1, "figure": "mean_nis"}) is None
    m.observe_fixes("ula-8", "v1", [1.0, 3.0, 8.0])  # 8.0 beyond the 95 % quantile (5.99)
    assert get("hynn_model_calibration", {**v1, "figure": "mean_nis"}) == 4.0
    assert get("hynn_model_calibration", {**v1, "figure": "inside_95"}) == 2 / 3
    assert get("hynn_model_calibration", {**v1, "figure": "fixes"}) == 3
    assert get("hynn_fix_nis_count", {"model": "ula-8"}) == 3
    assert get("hynn_fix_nis_bucket", {"model": "ula-8", "le": "5.99"}) == 2
    m.observe_fixes("ula-8", "v1", [2.0] * CALIBRATION_WINDOW)  # it forgets the first three
    assert get("hynn_model_calibration", {**v1, "figure": "mean_nis"}) == 2.0
    assert get("hynn_model_calibration", {**v1, "figure": "inside_95"}) == 1.0
    assert get("hynn_fix_nis_count", {"model": "ula-8"}) == 3 + CALIBRATION_WINDOW  # all time
    assert m.calibration_of("ula-8", "v1") == {
        "fixes": CALIBRATION_WINDOW,
        "mean_nis": 2.0,
        "inside_95": 1.0,
        "verdict": "fits",
    }
    assert m.calibration_of("ula-16", "v1") is None
    # another version of the model has a window of its own
    m.observe_fixes("ula-8", "v2", [30.0])
    assert get("hynn_model_calibration", {"model": "ula-8", "version": "v2", "figure": "fixes"})
    assert m.calibration_of("ula-8", "v2") == {
        "fixes": 1,
        "mean_nis": 30.0,
        "inside_95": 0.0,
        "verdict": "too_few_fixes",
    }
    assert get("hynn_model_calibration", {**v1, "figure": "mean_nis"}) == 2.0


def test_a_retired_versions_window_and_version_series_go_with_it() -> None:
    m = Metrics()
    get = m.registry.get_sample_value
    m.model_versions([("ula-8", "v1", False), ("ula-8", "v2", True)])
    m.observe_fixes("ula-8", "v1", [2.0])
    m.observe_fixes("ula-8", "v2", [2.0])
    assert get("hynn_model_version", {"model": "ula-8", "version": "v1"}) == 0
    assert get("hynn_model_version", {"model": "ula-8", "version": "v2"}) == 1
    m.model_versions([("ula-8", "v2", False), ("ula-8", "v3", True)])
    assert get("hynn_model_version", {"model": "ula-8", "version": "v1"}) is None
    assert m.calibration_of("ula-8", "v1") is None
    assert (
        get("hynn_model_calibration", {"model": "ula-8", "version": "v1", "figure": "fixes"})
        is None
    )
    assert m.calibration_of("ula-8", "v2") is not None


def test_a_replicas_windows_are_pooled_over_its_live_workers(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Each worker's window counts by its fixes; a gone worker's snapshot counts no more."""
    monkeypatch.setenv(MULTIPROC_ENV, str(tmp_path))
    m = Metrics()
    m.observe_fixes("ula-8", "v1", [1.0] * 10)
    peer = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        ReplicaFolder(tmp_path, peer.pid).write_snapshot(
            {"windows": [["ula-8", "v1", 50, 250.0, 20]]}
        )
        ReplicaFolder(tmp_path, 2**22 + 7).write_snapshot({"windows": [["ula-8", "v1", 5, 5.0, 5]]})
        assert m.calibration_of("ula-8", "v1") == {
            "fixes": 60,
            "mean_nis": (10.0 + 250.0) / 60,
            "inside_95": 30 / 60,
            "verdict": "drifting",
        }
        text = generate_latest(m.exposition).decode()
        assert 'hynn_model_calibration{figure="fixes",model="ula-8",version="v1"} 60.0' in text
    finally:
        peer.kill()
        peer.wait()
    assert not (tmp_path / f"worker-{2**22 + 7}.json").exists()  # the gone one's is cleaned
    assert m.calibration_of("ula-8", "v1")["fixes"] == 10  # type: ignore[index]
