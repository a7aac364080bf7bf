"""The drift drill: a site changes under a served model, its health figures say so, and a bundle
trained on the changed site, hot-swapped in, brings them back.

A k-NN bundle of the generator's default site (its covariance calibrated as a HyNN bundle's
std is) serves a real ``hynn serve``; robots' sessions on the default site keep its window of
accepted fixes calibrated. Then the site changes (the array's elements re-cabled: their phase
offsets change) and the same bundle's fixes scatter beyond what it states: the window's mean
NIS rises over the NIS-drift alert's bound and ``hynn models health`` exits 1. A bundle of the
changed site is swapped in (``POST /admin/models/reload``); new sessions refill the window (it
is per model id, like the alert's series, so it turns over once the new version's accepted
fixes fill it) and the command exits 0.
"""

from __future__ import annotations

import re
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
import yaml

from csi.channel import ChannelModel, ChannelParams
from csi.geometry import SQUARES_MM, antenna_indices
from csi.store import CsiStore
from csi.synthesis import synthesise_store
from service.observability import (
    CALIBRATION_WINDOW,
    DRIFT_MIN_FIXES,
    DRIFT_MIN_INSIDE_95,
    NIS_DRIFT_RANGE,
    verdict,
)
from tests.service.bundles import put_in_place, write_knn_bundle
from tests.service.conftest import ROOT, Server, start_server
from tests.service.frames import features_bytes

KNN = "ula-8-knn"
#: The changed site: the array's elements re-cabled, each one's phase offset by 0.4 rad (every
#: other one the other way): the default site's fixes scatter well beyond their stated sigma.
CHANGED = ChannelParams(
    element_gains=tuple(
        (int(c), 0.0, 0.4 * (-1) ** i) for i, c in enumerate(antenna_indices("ULA", 8))
    )
)
ROBOTS = 4  # one a square, on a circle inside it
BATCH = 100  # frames a request
HZ, SPEED_M_S = 2.0, 0.3


def test_the_drift_limits_are_the_alerts() -> None:
    """The NIS range and the fix count the service judges a window by are the alert's."""
    rules = yaml.safe_load((ROOT / "docker/prometheus/rules/alerts.yml").read_text())
    (rule,) = (
        r for g in rules["groups"] for r in g["rules"] if r.get("alert") == "HynnModelNisDrift"
    )

    def number(pattern: str) -> float:
        found = re.search(pattern, rule["expr"])
        assert found is not None, (pattern, rule["expr"])
        return float(found.group(1))

    low, high = number(r"mean5m < ([\d.]+)"), number(r"mean5m > ([\d.]+)")
    assert (low, high) == NIS_DRIFT_RANGE and number(r">= (\d+)") == DRIFT_MIN_FIXES


@pytest.mark.parametrize(
    ("fixes", "mean_nis", "inside", "expected"),
    [
        (DRIFT_MIN_FIXES, 2.0, 0.95, "fits"),
        (DRIFT_MIN_FIXES - 1, 9.0, 0.1, "too_few_fixes"),
        (CALIBRATION_WINDOW, NIS_DRIFT_RANGE[1] + 0.1, 0.9, "drifting"),
        (CALIBRATION_WINDOW, NIS_DRIFT_RANGE[0] - 0.1, 1.0, "drifting"),
        (CALIBRATION_WINDOW, 3.0, DRIFT_MIN_INSIDE_95 - 0.01, "drifting"),
    ],
)
def test_a_window_drifts_outside_the_limits(
    fixes: int, mean_nis: float, inside: float, expected: str
) -> None:
    assert verdict(fixes, mean_nis, inside) == expected


@pytest.fixture
def drill(tiny_store: CsiStore, tmp_path: Path) -> Iterator[tuple[Server, Path]]:
    """A server of the default site's bundle, and (``tmp_path / "changed"``) the changed
    site's bundle of the same model id."""
    changed_store = synthesise_store(tmp_path / "changed-store", pitch_mm=50.0, params=CHANGED)
    models = tmp_path / "models"
    write_knn_bundle(tiny_store, 8, models / KNN, calibrated=True)
    changed = tmp_path / "changed"
    write_knn_bundle(changed_store, 8, changed, model_id=KNN, params=CHANGED, calibrated=True)
    keys = tmp_path / "admin-keys"
    keys.write_text("ops:secret\n")
    server = start_server(models, tmp_path / "server.log", "--admin-keys-file", str(keys))
    yield server, models
    server.stop()


def _circle_mm(square: int, n: int) -> np.ndarray:
    """A robot's route: a circle inside one square at :data:`SPEED_M_S`."""
    (x0, x1), (y0, y1) = SQUARES_MM[square]
    centre, radius = np.array([(x0 + x1) / 2, (y0 + y1) / 2]), 0.3 * (x1 - x0)
    angle = SPEED_M_S * 1e3 / HZ / radius * np.arange(n)
    return centre + radius * np.stack([np.cos(angle), np.sin(angle)], axis=1)


def _accepted(client: httpx.Client) -> float:
    """All accepted fixes of the model so far (``hynn_fix_nis_count``)."""
    for line in client.get("/metrics").text.splitlines():
        if line.startswith(f'hynn_fix_nis_count{{model="{KNN}"}}'):
            return float(line.split()[-1])
    return 0.0


def _robots_until_refilled(client: httpx.Client, params: ChannelParams, seed: int) -> int:
    """New sessions, one a square, fed frames of the site ``params`` until the model's window
    holds only their accepted fixes; the frames sent."""
    start, sent = _accepted(client), 0
    channel = ChannelModel("ULA", params)
    cols = list(antenna_indices("ULA", 8))
    rng = np.random.default_rng(seed)
    for _ in range(8):  # each round's robots drive 60 s; bounded
        for square in range(ROBOTS):
            r = client.post("/sessions", json={"model": KNN})
            assert r.status_code == 201, r.text
            sid = r.json()["session_id"]
            route = _circle_mm(square, 3 * BATCH)
            frames = channel.csi(route, rng=rng)[:, cols]
            for i in range(0, len(route), BATCH):
                ts = ",".join(f"{(j + 1) / HZ:.3f}" for j in range(i, i + BATCH))
                r = client.post(
                    "/locate/batch",
                    content=features_bytes(frames[i : i + BATCH], "cartesian"),
                    params={"session_id": sid, "layout": "cartesian", "timestamps": ts},
                    headers={"content-type": "application/octet-stream"},
                )
                assert r.status_code == 200, r.text
                sent += BATCH
            client.delete(f"/sessions/{sid}")
        if _accepted(client) - start >= CALIBRATION_WINDOW:
            return sent
    raise AssertionError(f"the window did not refill in {sent} frames")


def _live(client: httpx.Client) -> dict[str, Any]:
    (model,) = (m for m in client.get("/models").json() if m["current"])
    live: dict[str, Any] = model["live_calibration"]
    return {**live, "version": model["version"]}


def _health(server: Server) -> subprocess.CompletedProcess[str]:
    cmd = [sys.executable, "-m", "hynn", "models", "health", "--url", server.url]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=60, cwd=ROOT)


@pytest.mark.slow
def test_a_changed_site_drifts_and_a_hot_swapped_bundle_brings_it_back(
    drill: tuple[Server, Path],
) -> None:
    server, models = drill
    low, high = NIS_DRIFT_RANGE
    figures = []
    with server.client() as client:
        sent = _robots_until_refilled(client, ChannelParams(), seed=1)
        before = _live(client)
        figures.append(("default site", sent, before))
        assert before["verdict"] == "fits" and low <= before["mean_nis"] <= high, before
        assert _health(server).returncode == 0

        sent = _robots_until_refilled(client, CHANGED, seed=2)
        during = _live(client)
        figures.append(("changed site", sent, during))
        assert during["verdict"] == "drifting" and during["mean_nis"] > high, during
        assert (
            f'hynn_model_calibration{{figure="mean_nis",model="{KNN}",version="{during["version"]}"}}'
            in client.get("/metrics").text
        )
        health = _health(server)
        assert health.returncode == 1, health.stdout + health.stderr
        assert "DRIFTING" in health.stdout

        put_in_place(models.parent / "changed", models / KNN)
        r = client.post("/admin/models/reload", headers={"X-API-Key": "secret"})
        assert r.status_code == 200, r.text
        sent = _robots_until_refilled(client, CHANGED, seed=3)
        after = _live(client)
        figures.append(("changed site, its bundle swapped in", sent, after))
        print()
        for what, n, live in figures:
            print(
                f"drift drill, {what}: {n} frames sent; window of {live['fixes']} fixes of "
                f"{live['version']}: mean NIS {live['mean_nis']:.2f}, "
                f"{100 * live['inside_95']:.0f} % inside the 95 % ellipse ({live['verdict']})"
            )
        assert after["version"] != during["version"]
        assert after["verdict"] == "fits" and low <= after["mean_nis"] <= high
        health = _health(server)
        assert health.returncode == 0, health.stdout + health.stderr
        print(health.stdout)
