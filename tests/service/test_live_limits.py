"""The live feed's cost follows what changed, never the number of feeds: one store poll per owner
fanned out to its feeds (a fake store counts the polls), and over a real ``hynn serve`` the
per-key cap, the lifetime, a departed client's slot, and another key's feeds not slowing
``/locate``."""

from __future__ import annotations

import asyncio
import contextlib
import os
import select
import socket
import statistics
import threading
import time
from collections.abc import AsyncGenerator, Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, cast
from unittest.mock import ANY
from urllib.parse import urlsplit

import httpx
import orjson
import pytest

from service.api.deps import AppState
from service.api.live import feed
from service.api.live_hub import LiveHub
from service.settings import Settings
from service.store.records import OwnerPoll, SessionRecord, SessionStore, StoreUnavailable
from tests.conftest import eventually
from tests.service.conftest import Server, ServerFactory, events
from tests.service.frames import csi_json, features_bytes, frames_at, straight_route_mm

KNN8 = "ula-8-knn"
ALPHA, BETA = "alpha", "beta"


# --- the hub over a fake store --------------------------------------------------------------


@dataclass
class FakeStore:
    """``poll_owner`` over records in memory, each stamped by a write counter; counts polls."""

    records: dict[str, tuple[int, SessionRecord]] = field(default_factory=dict)
    writes: int = 0
    polls: dict[str | None, int] = field(default_factory=dict)
    down: bool = False

    def write(self, record: SessionRecord, frames: int = 1) -> None:
        start = record.frames
        record.frames += frames
        rows: list[list[float | None]] = [[start + k + 1.0, *[0.0] * 13] for k in range(frames)]
        record.remember(rows)
        self.writes += 1
        self.records[record.session_id] = (self.writes, record.model_copy(deep=True))

    async def poll_owner(self, owner: str | None, limit: int, cursor: int | None) -> OwnerPoll:
        self.polls[owner] = self.polls.get(owner, 0) + 1
        if self.down:
            raise StoreUnavailable("the session store is restarting")
        mine = sorted(
            ((w, r) for w, r in self.records.values() if r.owner == owner),
            key=lambda wr: -wr[0],
        )[:limit]
        changed = [r for w, r in mine if cursor is None or w > cursor]
        return OwnerPoll([r.session_id for _, r in mine], changed, self.writes)

    async def close(self) -> None:
        return None


def fake_state(store: FakeStore, **settings: Any) -> AppState:
    return AppState(settings=Settings(**settings), store=cast(SessionStore, store))


async def next_event(stream: AsyncGenerator[bytes, None], timeout: float = 5.0) -> tuple[str, Any]:
    """The next named event of a feed (heartbeat comments skipped)."""
    async with asyncio.timeout(timeout):
        while True:
            chunk = await anext(stream)
            if chunk.startswith(b"event: "):
                head, data = chunk.split(b"\n", 1)
                return head[7:].decode(), orjson.loads(data[6:].strip())


def seqs(update: dict[str, Any], session_id: str) -> list[int]:
    (s,) = [s for s in update["sessions"] if s["session_id"] == session_id]
    return [int(row[0]) for row in s["rows"]]


def test_one_owner_has_one_poll_whatever_its_feeds() -> None:
    async def go() -> None:
        store = FakeStore()
        state = fake_state(store, live_min_interval_s=0.1)
        robot = SessionRecord(model_id=KNN8, owner="b")
        other = SessionRecord(model_id=KNN8, owner="a")
        store.write(robot, 3)
        store.write(other, 2)
        feeds = [feed(state, "b", 0.05, 500) for _ in range(10)]  # 0.05 s: raised to 0.1
        for name, world in await asyncio.gather(*map(next_event, feeds)):
            assert name == "map" and world["interval"] == 0.1 and world["limit"] == 200
        for name, first in await asyncio.gather(*map(next_event, feeds)):
            assert name == "update" and [s["session_id"] for s in first["sessions"]] == [
                robot.session_id
            ]
            assert seqs(first, robot.session_id) == [1, 2, 3]
        hub: LiveHub = state.live
        assert hub.subscribers("b") == 10 and hub.pollers() == 1
        start, polls = time.monotonic(), store.polls["b"]
        for _ in range(5):
            store.write(robot)
            # every feed gets every new row once
            for name, update in await asyncio.gather(*map(next_event, feeds)):
                assert name == "update" and update["ended"] == []
                assert seqs(update, robot.session_id) == [robot.frames]
        elapsed = time.monotonic() - start
        # one poll per interval for the ten (ten feeds polling alone would be ten times that)
        assert store.polls["b"] - polls <= elapsed / 0.1 + 3
        assert "a" not in store.polls  # nobody watches owner a
        # a late joiner gets the whole trail at once, from what the poller already read
        late = feed(state, "b", 0.1, 50)
        assert (await next_event(late))[0] == "map"
        name, update = await next_event(late, timeout=0.5)
        assert seqs(update, robot.session_id) == list(range(1, robot.frames + 1))
        for f in [*feeds, late]:
            await f.aclose()
        assert hub.subscribers("b") == 0
        await asyncio.sleep(0)
        assert hub.pollers() == 0  # the poller stops with the last feed
        settled = store.polls["b"]
        # owner a's poller at the same interval marks the time: by its second poll, one
        # interval after its first, a poller of b's still running would have polled too
        witness = feed(state, "a", 0.1, 50)
        assert (await next_event(witness))[0] == "map"
        await next_event(witness)  # a's first poll
        store.write(other)
        await next_event(witness)  # a's next poll: an interval later
        assert store.polls["b"] == settled
        await witness.aclose()

    asyncio.run(go())


def test_a_slow_feed_catches_up_at_once_and_each_feed_keeps_to_its_limit() -> None:
    async def go() -> None:
        store = FakeStore()
        state = fake_state(store, live_min_interval_s=0.05)
        robots = [SessionRecord(model_id=KNN8, owner=None) for _ in range(3)]
        for r in robots:
            store.write(r)
        ids = [r.session_id for r in robots]
        fast, slow, one = (feed(state, None, 0.05, n) for n in (50, 50, 1))
        for f in (fast, slow, one):
            assert (await next_event(f))[0] == "map"
        for f in (fast, slow):
            _, first = await next_event(f)
            assert [s["session_id"] for s in first["sessions"]] == ids[::-1]  # latest first
        _, first = await next_event(one)
        assert [s["session_id"] for s in first["sessions"]] == [ids[2]]
        for _ in range(6):  # the slow feeds read nothing meanwhile
            store.write(robots[0])
            _, update = await next_event(fast)
            assert seqs(update, ids[0]) == [robots[0].frames]
        _, caught_up = await next_event(slow)  # one event with everything it missed
        assert seqs(caught_up, ids[0]) == list(range(2, 8)) and caught_up["ended"] == []
        _, caught_up = await next_event(one)  # robot 0 is now the latest: it replaces robot 2
        assert seqs(caught_up, ids[0]) == list(range(1, 8)) and caught_up["ended"] == [ids[2]]
        del store.records[ids[0]]
        for f in (fast, slow):
            _, update = await next_event(f)
            assert update["sessions"] == [] and update["ended"] == [ids[0]]
        _, update = await next_event(one)
        assert [s["session_id"] for s in update["sessions"]] == [ids[2]]
        assert update["ended"] == [ids[0]]
        await fast.aclose()
        await slow.aclose()
        # the poll's limit is 1 now: robot 1 was never read at it, and comes in unwritten
        polled = store.polls[None]
        await asyncio.to_thread(  # a poll at the new limit, whenever it comes
            eventually,
            lambda: store.polls[None] >= polled + 2,
            timeout_s=5.0,
            what="a poll at the new limit",
            interval_s=0.01,
        )
        del store.records[ids[2]]
        _, update = await next_event(one)
        assert seqs(update, ids[1]) == [1] and update["ended"] == [ids[2]]
        await one.aclose()
        assert state.live.subscribers(None) == 0

    asyncio.run(go())


def test_a_new_feed_hears_at_once_and_an_outage_is_an_event() -> None:
    async def go() -> None:
        store = FakeStore()
        state = fake_state(store, live_min_interval_s=0.05)
        empty = feed(state, "c", 0.05, 10)
        assert (await next_event(empty))[0] == "map"
        # no session: the first update still comes (a page that reconnected ends what it had)
        assert await next_event(empty) == ("update", {"time": ANY, "sessions": [], "ended": []})
        store.down = True
        name, error = await next_event(empty)
        assert name == "error" and "restarting" in error["detail"]
        store.down = False
        robot = SessionRecord(model_id=KNN8, owner="c")
        store.write(robot, 2)
        name, update = await next_event(empty, timeout=3.0)  # after the store's Retry-After
        assert name == "update" and seqs(update, robot.session_id) == [1, 2]
        await empty.aclose()

    asyncio.run(go())


# --- over a real server ---------------------------------------------------------------------


@pytest.fixture
def serve(server_factory: ServerFactory) -> Callable[..., Server]:
    """``hynn serve`` with keys alpha and beta and more ``HYNN_*`` settings in its environment."""

    def make(**env: str) -> Server:
        return server_factory(env={"HYNN_API_KEYS": orjson.dumps([ALPHA, BETA]).decode(), **env})

    return make


class RawFeed:
    """A /live request on its own socket, read by hand: closing it is a client going away."""

    def __init__(self, url: str, key: str, query: str = "interval=0.05&limit=500") -> None:
        parts = urlsplit(url)
        self.sock = socket.create_connection((parts.hostname, parts.port), timeout=10)
        request = (
            f"GET /live?{query} HTTP/1.1\r\nHost: {parts.netloc}\r\nX-API-Key: {key}\r\n"
            "Accept: text/event-stream\r\n\r\n"
        )
        self.sock.sendall(request.encode())
        self.data = b""
        while b"\r\n\r\n" not in self.data:
            self.recv()
        head = self.data.split(b"\r\n\r\n", 1)[0].decode()
        self.status = int(head.split()[1])
        self.headers = {
            k.strip().lower(): v.strip()
            for k, v in (line.split(":", 1) for line in head.split("\r\n")[1:])
        }

    def recv(self) -> bytes:
        chunk = self.sock.recv(1 << 16)
        if not chunk:
            raise ConnectionError("the server closed the feed")
        self.data += chunk
        return chunk

    def wait_for(self, marker: bytes) -> None:
        while marker not in self.data:
            self.recv()

    def close(self) -> None:
        self.sock.close()


@contextlib.contextmanager
def reading(feeds: list[RawFeed]) -> Iterator[None]:
    """Read what the feeds send (into their ``data``), in a thread, while the ``with`` lasts."""
    stop = threading.Event()

    def run() -> None:
        socks = {f.sock: f for f in feeds}
        while not stop.is_set():
            ready, _, _ = select.select(list(socks), [], [], 0.05)
            for s in ready:
                try:
                    chunk = s.recv(1 << 16)
                except OSError:
                    chunk = b""
                if chunk:
                    socks[s].data += chunk
                else:
                    socks.pop(s)
            if not socks:
                return

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    try:
        yield
    finally:
        stop.set()
        thread.join(5)


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of a process, from /proc (Linux)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def locate_median_ms(client: httpx.Client, n: int = 40, budget_s: float = 15.0) -> float:
    """The median time of ``n`` stateless /locate (fewer when they take over ``budget_s``)."""
    body = {
        "model": KNN8,
        "csi": csi_json(frames_at(straight_route_mm((0, 1500), (0, 0), 1), 8)[0]),
    }
    times: list[float] = []
    start = time.monotonic()
    while len(times) < n and (len(times) < 5 or time.monotonic() - start < budget_s):
        t0 = time.perf_counter()
        r = client.post("/locate", json=body)
        times.append(time.perf_counter() - t0)
        assert r.status_code == 200, r.text
    return statistics.median(times) * 1000.0


def open_feeds(server: Server, key: str, n: int) -> list[RawFeed]:
    feeds = [RawFeed(server.url, key) for _ in range(n)]
    for f in feeds:
        assert f.status == 200, f.data
        f.wait_for(b"event: map")
    return feeds


@pytest.mark.slow
@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads CPU time from /proc")
def test_forty_feeds_of_one_key_do_not_slow_another_keys_locate(
    serve: Callable[..., Server],
) -> None:
    server = serve(
        HYNN_MAX_FEEDS_PER_KEY="64",
        HYNN_MAX_FEEDS="64",
        HYNN_FRAME_BURST_PER_KEY="100000",  # key B's fleet is written at once
        HYNN_FRAMES_PER_S_PER_KEY="100000",
    )
    with (
        server.client(headers={"X-API-Key": ALPHA}) as a,
        server.client(headers={"X-API-Key": BETA}) as b,
    ):
        route = features_bytes(frames_at(straight_route_mm((-800, 1500), (10, 5), 20), 8))
        theirs = []
        for _ in range(100):  # key B's fleet, each session's trail full
            sid = b.post("/sessions", json={"model": KNN8}).json()["session_id"]
            r = b.post(
                "/locate/batch",
                content=route,
                params={"session_id": sid, "timestamps": ",".join(str(0.1 * k) for k in range(20))},
                headers={"content-type": "application/octet-stream"},
            )
            assert r.status_code == 200, r.text
            theirs.append(sid)
        idle = locate_median_ms(a)
        feeds = open_feeds(server, BETA, 40)
        for f in feeds:
            f.wait_for(theirs[-1].encode())  # the first update: key B's sessions
        with reading(feeds):
            time.sleep(0.5)
            loaded = locate_median_ms(a)
            assert loaded <= 3.0 * idle + 5.0, (idle, loaded)
            # key B's feeds work all the same: each gets a new frame of key B's
            seen = [len(f.data) for f in feeds]
            r = b.post(
                "/locate/batch",
                content=features_bytes(frames_at(straight_route_mm((0, 1500), (0, 0), 1), 8)),
                params={"session_id": theirs[0], "timestamps": "5.0"},
                headers={"content-type": "application/octet-stream"},
            )
            assert r.status_code == 200, r.text
            eventually(
                lambda: all(
                    theirs[0].encode() in f.data[n:] for f, n in zip(feeds, seen, strict=True)
                ),
                timeout_s=5.0,
                what="key B's new frame on every feed",
            )
        for f in feeds:
            f.close()
        # the feeds gone, the server is idle again (and takes new feeds: all slots are back)
        time.sleep(1.5)
        t0, c0 = time.monotonic(), cpu_seconds(server.process.pid)
        time.sleep(2.0)
        busy = (cpu_seconds(server.process.pid) - c0) / (time.monotonic() - t0)
        assert busy < 0.3, busy
        again = open_feeds(server, BETA, 40)
        for f in again:
            f.close()


@pytest.mark.slow
def test_a_keys_fifth_feed_is_refused_and_a_closed_feed_gives_its_slot_back(
    serve: Callable[..., Server],
) -> None:
    server = serve()
    feeds = open_feeds(server, BETA, 4)  # max_feeds_per_key: 4 by default
    fifth = RawFeed(server.url, BETA)
    assert fifth.status == 429 and int(fifth.headers["retry-after"]) >= 1
    fifth.wait_for(b"}")
    assert b"open feeds" in fifth.data
    fifth.close()
    other = RawFeed(server.url, ALPHA)  # another key still gets its feed
    assert other.status == 200
    other.wait_for(b"event: map")
    for f in feeds:
        f.close()

    def slots_back() -> bool:
        reopened = [RawFeed(server.url, BETA) for _ in range(4)]
        for f in reopened:
            f.close()
        return all(f.status == 200 for f in reopened)

    eventually(  # within about an interval the slots are back
        slots_back, timeout_s=2.0, what="the closed feeds' slots back", interval_s=0.1
    )
    other.close()
    with server.client() as c:
        metrics = c.get("/metrics").text
    assert 'hynn_refusals_total{reason="feeds_per_key"}' in metrics


@pytest.mark.slow
def test_a_feed_ends_after_its_lifetime_and_the_next_one_starts_afresh(
    serve: Callable[..., Server],
) -> None:
    server = serve(HYNN_LIVE_MAX_LIFETIME_S="1.5", HYNN_MAX_FEEDS_PER_KEY="1")
    with server.client(headers={"X-API-Key": ALPHA}) as a:
        sid = a.post("/sessions", json={"model": KNN8}).json()["session_id"]
        t0 = time.monotonic()
        first = RawFeed(server.url, ALPHA, "interval=0.1")
        assert first.status == 200
        first.sock.settimeout(0.2)

        def ended() -> bool:  # the chunked body's end: the feed is over
            if b"\r\n0\r\n\r\n" not in first.data:
                with contextlib.suppress(TimeoutError):
                    first.recv()
            return b"\r\n0\r\n\r\n" in first.data

        eventually(ended, timeout_s=10.0, what="the feed's end", interval_s=0.0)
        assert 1.4 < time.monotonic() - t0 < 5.0
        text = first.data.decode()
        assert text.index("event: map") < text.index("event: update") < text.index("event: end")
        assert "reconnect" in text[text.index("event: end") :]
        first.close()
        with a.stream("GET", "/live") as response:  # its one slot is free again
            assert response.status_code == 200
            stream = events(response)
            assert next(stream)[0] == "map"
            name, update = next(stream)
            assert name == "update" and update["sessions"][0]["session_id"] == sid
