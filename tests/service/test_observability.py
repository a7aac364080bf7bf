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
