"""The compose topology without Docker: two replicas behind a round robin, one Redis.

Frames of one robot session alternate between two `hynn serve` processes that share a
redis-server; the filtered track must be the one a single server computes, frame for frame,
including a kidnapping that the gate rejects and the re-initialisation recovers.
"""

from __future__ import annotations

from pathlib import Path

import httpx
import numpy as np

from tests.service.conftest import Redis, ServerFactory
from tests.service.frames import csi_json, frames_at, straight_route_mm

MODEL = "ula-16-knn"


def _route_frames() -> list[dict[str, object]]:
    before = straight_route_mm((-1300.0, 2900.0), (25.0, 15.0), 10)
    after = straight_route_mm((-400.0, 3700.0), (-20.0, -10.0), 8)  # kidnapped at frame 10
    h = frames_at(np.concatenate([before, after]), 16, seed=5)
    return [{"timestamp": 0.25 * i, "csi": csi_json(f)} for i, f in enumerate(h)]


def _track(clients: list[httpx.Client], frames: list[dict[str, object]]) -> list[dict]:
    session = {"model": MODEL, "kalman": {"mode": "tuned"}}
    sid = clients[0].post("/sessions", json=session).json()["session_id"]
    track = []
    for i, frame in enumerate(frames):
        response = clients[i % len(clients)].post("/locate", json={"session_id": sid, **frame})
        assert response.status_code == 200, response.text
        body = response.json()
        track.append({k: body[k] for k in ("raw", "filtered", "covariance", "accepted")})
    return track


def test_alternating_replicas_give_the_single_server_track(
    server_factory: ServerFactory, redis_server: Redis, models_dir: Path
) -> None:
    frames = _route_frames()
    single = server_factory(models=models_dir / MODEL)
    with single.client() as c:
        reference = _track([c], frames)
    a = server_factory("--session-store", redis_server.url, models=models_dir / MODEL)
    b = server_factory("--session-store", redis_server.url, models=models_dir / MODEL)
    with a.client() as ca, b.client() as cb:
        shared = _track([ca, cb], frames)
    assert not all(step["accepted"] for step in reference)  # the kidnapping was gated
    for ours, ref in zip(shared, reference, strict=True):
        assert ours["accepted"] == ref["accepted"]
        for key in ("raw", "filtered"):
            for axis in ref[key]:
                assert ours[key][axis] == ref[key][axis]
        np.testing.assert_array_equal(ours["covariance"], ref["covariance"])
