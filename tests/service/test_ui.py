"""The live map over HTTP: the page and its files, and the /live feed (what each key sees, what a
frame puts on a session's trail, the sessions that end, bad queries)."""

from __future__ import annotations

import re
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest

from csi.geometry import antenna_indices, array_geometry
from csi.synthesis import synthesise_store
from service.api.ui import ASSETS, STATIC
from service.store.records import TRAIL_FIELDS, TRAIL_LENGTH
from tests.service.bundles import write_knn_bundle
from tests.service.conftest import Redis, Server, ServerFactory, events
from tests.service.frames import features_bytes, frames_at, straight_route_mm

KNN8 = "ula-8-knn"
ALPHA, BETA = "alpha-key", "beta-key"


def next_update(stream: Iterator[tuple[str, Any]]) -> dict[str, Any]:
    for name, data in stream:
        if name == "update":
            return dict(data)
    raise AssertionError("the feed ended")


def post_frames(
    client: httpx.Client, session_id: str, times: list[float], last_of: int | None = None
) -> None:
    """The frames of a straight route at ``times``, in one /locate/batch (one store update);
    ``last_of``: only the last frame of the ``last_of`` such frames (one sent again)."""
    route = frames_at(straight_route_mm((-800.0, 1500.0), (10.0, 5.0), last_of or len(times)), 8)
    route = route[-len(times) :]
    r = client.post(
        "/locate/batch",
        content=features_bytes(route),
        params={
            "session_id": session_id,
            "timestamps": ",".join(map(repr, times)),
            "layout": "polar",
        },
        headers={"content-type": "application/octet-stream"},
    )
    assert r.status_code == 200, r.text


def test_page_and_its_files_are_served_and_need_nothing_online(server: Server) -> None:
    with server.client() as c:
        page = c.get("/ui")
        assert page.status_code == 200 and page.headers["content-type"].startswith("text/html")
        assert '<canvas id="map"' in page.text and 'src="ui/map.js"' in page.text
        assert 'src="ui/health.js"' in page.text and '<table id="models"' in page.text
        for name, media in ASSETS.items():
            r = c.get(f"/ui/{name}")
            assert r.status_code == 200 and r.headers["content-type"].startswith(media)
        missing = c.get("/ui/index.html.bak")
        assert missing.status_code == 404 and "no such file" in missing.json()["detail"]
    for path in STATIC.iterdir():  # offline: no CDN, no font or script from elsewhere
        assert not re.search(r"(https?:)?//[a-z0-9.-]+\.[a-z]{2,}/", path.read_text()), path


def test_feed_refuses_bad_queries_and_missing_keys(server_factory: ServerFactory) -> None:
    keyed = server_factory(api_keys=[ALPHA])
    with keyed.client() as c:
        assert c.get("/live").status_code == 401
        assert c.get("/ui").status_code == 200  # the page itself asks for the key
        for query, field in (
            ("interval=0", "interval"),
            ("limit=0", "limit"),
            ("limit=x", "limit"),
        ):
            r = c.get(f"/live?{query}", headers={"X-API-Key": ALPHA})
            assert r.status_code == 422 and field in r.json()["detail"], r.text


def test_feed_shows_each_key_its_own_sessions_with_every_new_result(
    server_factory: ServerFactory,
) -> None:
    keyed = server_factory(api_keys=[ALPHA, BETA])
    with (
        keyed.client(headers={"X-API-Key": ALPHA}) as a,
        keyed.client(headers={"X-API-Key": BETA}) as b,
    ):
        mine = a.post("/sessions", json={"model": KNN8}).json()["session_id"]
        theirs = b.post("/sessions", json={"model": KNN8}).json()["session_id"]
        post_frames(a, mine, [0.0, 0.2, 0.4])
        post_frames(a, mine, [0.4], last_of=3)  # the last frame again (a retry): no second row
        post_frames(b, theirs, [0.0])
        with a.stream("GET", "/live", params={"interval": 0.05}) as response:
            assert response.status_code == 200
            assert response.headers["content-type"].startswith("text/event-stream")
            stream = events(response)
            name, world = next(stream)
            assert name == "map" and world["trail_fields"] == list(TRAIL_FIELDS)
            assert len(world["squares"]) == 4 and len(world["models"][KNN8]["antennas"]) == 8
            # the feed as the server bounded it: 0.05 s raised to HYNN_LIVE_MIN_INTERVAL_S
            assert (world["interval"], world["limit"]) == (0.1, 50)
            first = next_update(stream)
            assert [s["session_id"] for s in first["sessions"]] == [mine]  # never theirs
            (s,) = first["sessions"]
            assert s["model_id"] == KNN8 and s["frames"] == 3 and s["skipped"] == 0
            col = {f: i for i, f in enumerate(TRAIL_FIELDS)}
            assert [r[col["seq"]] for r in s["rows"]] == [1, 2, 3]
            assert [r[col["t"]] for r in s["rows"]] == pytest.approx([0.0, 0.2, 0.4])
            for row in s["rows"]:
                assert row[col["x"]] is not None and row[col["pxx"]] > 0
                assert row[col["inference_ms"]] > 0 and row[col["flags"]] & 1  # accepted
            # More frames at once than the trail keeps, then the session ends: only what is new
            # comes, the frames that left the trail unseen are counted, the end is announced.
            post_frames(a, mine, [0.6 + 0.2 * k for k in range(TRAIL_LENGTH + 5)])
            later = next_update(stream)
            (s,) = later["sessions"]
            seqs = [r[col["seq"]] for r in s["rows"]]
            assert seqs == list(range(9, TRAIL_LENGTH + 9)) and s["skipped"] == 5
            assert a.delete(f"/sessions/{mine}").status_code == 204
            end = next_update(stream)
            assert end["sessions"] == [] and end["ended"] == [mine]


def test_feed_of_one_server_shows_the_frames_another_served(
    server_factory: ServerFactory, redis_server: Redis
) -> None:
    """Two replicas sharing Redis: the store sees every frame, so either one's feed shows all."""
    a = server_factory("--session-store", redis_server.url)
    b = server_factory("--session-store", redis_server.url)
    with a.client() as ca, b.client() as cb:
        session = ca.post("/sessions", json={"model": KNN8}).json()["session_id"]
        post_frames(ca, session, [0.0, 0.2])
        with cb.stream("GET", "/live", params={"interval": 0.05}) as response:
            stream = events(response)
            assert next(stream)[0] == "map"
            (s,) = next_update(stream)["sessions"]
            assert s["session_id"] == session and s["frames"] == 2 and len(s["rows"]) == 2
            post_frames(ca, session, [0.4])
            (s,) = next_update(stream)["sessions"]
            assert [row[0] for row in s["rows"]] == [3] and s["frames"] == 3


def test_the_map_places_a_distributed_arrays_elements_around_the_area(
    server_factory: ServerFactory, tmp_path: Path
) -> None:
    """A DIS bundle's entry in the map: one element of each of the eight sub-arrays around the
    area, where ``csi.geometry`` (the shared files' positions) puts them, which the page draws
    and fits its view to."""
    store = synthesise_store(tmp_path / "dis-100mm", pitch_mm=100.0, array="DIS")
    models = tmp_path / "models"
    write_knn_bundle(store, 8, models / "dis-8-knn")
    server = server_factory(models=models)
    with server.client() as client, client.stream("GET", "/live") as response:
        name, world = next(events(response))
    entry = world["models"]["dis-8-knn"]
    expected = array_geometry("DIS").positions_mm[list(antenna_indices("DIS", 8)), :2] / 1000
    assert name == "map" and entry["array"] == "DIS" and entry["n_antennas"] == 8
    assert np.allclose(entry["antennas"], expected, atol=1e-4)
    centre = np.array([-0.04, 2.59])  # the four squares' centre (m)
    bearings = np.degrees(np.arctan2(*(np.array(entry["antennas"]) - centre).T[::-1])) % 360
    assert np.all(np.diff(np.sort(bearings)) > 20)  # all around it, not on one side
