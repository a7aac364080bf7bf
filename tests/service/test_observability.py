"""Metrics: remembered label children count into the exposition like prometheus_client's."""

from __future__ import annotations

from prometheus_client import generate_latest

from service.observability import Metrics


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


def test_a_models_calibration_covers_its_latest_accepted_fixes() -> None:
    from service.observability import CALIBRATION_WINDOW

    m = Metrics()
    get = m.registry.get_sample_value
    m.observe_fixes("ula-8", [])  # nothing accepted: nothing to say yet
    assert get("hynn_model_calibration", {"model": "ula-8", "figure": "mean_nis"}) is None
    m.observe_fixes("ula-8", [1.0, 3.0, 8.0])  # 8.0 beyond the 95 % quantile (5.99)
    assert get("hynn_model_calibration", {"model": "ula-8", "figure": "mean_nis"}) == 4.0
    inside = get("hynn_model_calibration", {"model": "ula-8", "figure": "inside_95"})
    assert inside == 2 / 3
    assert get("hynn_fix_nis_count", {"model": "ula-8"}) == 3
    assert get("hynn_fix_nis_bucket", {"model": "ula-8", "le": "5.99"}) == 2
    m.observe_fixes("ula-8", [2.0] * CALIBRATION_WINDOW)  # the window forgets the first three
    assert get("hynn_model_calibration", {"model": "ula-8", "figure": "mean_nis"}) == 2.0
    assert get("hynn_model_calibration", {"model": "ula-8", "figure": "inside_95"}) == 1.0
    assert get("hynn_fix_nis_count", {"model": "ula-8"}) == 3 + CALIBRATION_WINDOW  # all time
    assert m.calibration_of("ula-8") == {
        "fixes": CALIBRATION_WINDOW,
        "mean_nis": 2.0,
        "inside_95": 1.0,
        "verdict": "fits",
    }
    assert m.calibration_of("ula-16") is None
