"""The per-key limits' building blocks: the frame token bucket and the connection slots."""

from __future__ import annotations

import pytest

from service.quotas import RateBudget, Refused, Slots, TokenBucket


def test_token_bucket_grants_the_burst_then_the_rate() -> None:
    bucket = TokenBucket(rate=10.0, burst=5.0, tokens=5.0, stamp=0.0)
    assert bucket.take(5, now=0.0) == 0.0
    assert bucket.take(1, now=0.0) == pytest.approx(0.1)
    assert bucket.take(1, now=0.1) == 0.0  # one token came back in 0.1 s
    assert bucket.take(10, now=0.1) == pytest.approx(1.0)


def test_frame_budget_is_per_owner_with_retry_after() -> None:
    now = [0.0]
    budget = RateBudget(rate=100.0, burst=10, clock=lambda: now[0])
    budget.charge("b", 10)
    with pytest.raises(Refused) as refused:
        budget.charge("b", 5)
    assert refused.value.status == 429 and refused.value.reason == "frame_rate"
    assert refused.value.retry_after == "1"  # 0.05 s rounds up to whole seconds
    budget.charge("a", 10)  # another key's budget is untouched
    now[0] = 0.05
    budget.charge("b", 5)
    with pytest.raises(Refused):
        budget.charge("a", 11)  # more than the burst at once can never pass
    for _ in range(100):
        budget.charge(None, 1000)  # no API key: one tenant, bounded by load shedding only


def test_slots_without_a_key_have_only_the_servers_cap() -> None:
    slots = Slots("streams", per_key=1, total=3)
    for _ in range(3):
        slots.acquire(None)
    with pytest.raises(Refused) as total:
        slots.acquire(None)
    assert total.value.status == 503


def test_slots_cap_per_key_and_in_all() -> None:
    slots = Slots("feeds", per_key=2, total=3)
    slots.acquire("a")
    slots.acquire("a")
    with pytest.raises(Refused) as per_key:
        slots.acquire("a")
    assert (per_key.value.status, per_key.value.reason) == (429, "feeds_per_key")
    slots.acquire("b")
    with pytest.raises(Refused) as total:
        slots.acquire("c")
    assert (total.value.status, total.value.reason) == (503, "feeds")
    slots.release("a")
    with slots.hold("c"):
        assert slots.held_by("c") == 1 and slots.count == 3
    assert slots.held_by("c") == 0 and slots.count == 2


def test_a_key_over_its_rate_is_refused_before_its_body_is_read() -> None:
    """The admission gate answers a key with an empty bucket from its header alone: a body
    that the route would refuse as not JSON (422) gets the 429, another key's is still read."""
    import asyncio

    import httpx

    from service.app import create_app
    from service.settings import Settings
    from service.store.memory import MemorySessionStore

    settings = Settings(
        api_keys=["a:key-a", "b:key-b"], sessions_per_s_per_key=0.01, session_burst_per_key=2
    )
    a, b = {"X-API-Key": "key-a"}, {"X-API-Key": "key-b"}
    as_json = {"content-type": "application/json"}

    async def go() -> None:
        app = create_app(settings, MemorySessionStore())  # no models: creations end in 503
        transport = httpx.ASGITransport(app=app)
        async with httpx.AsyncClient(transport=transport, base_url="http://app") as c:
            for _ in range(2):  # b's burst, spent (the route charges before it finds no model)
                assert (await c.post("/sessions", json={}, headers=b)).status_code == 503
            over = await c.post("/sessions", content=b"{not json", headers={**b, **as_json})
            assert over.status_code == 429 and int(over.headers["retry-after"]) >= 1
            assert "session creations/s" in over.json()["detail"]
            other = await c.post("/sessions", content=b"{not json", headers={**a, **as_json})
            assert other.status_code == 422  # read: FastAPI refuses it as invalid JSON
            wrong = await c.post("/sessions", json={}, headers={"X-API-Key": "nope"})
            assert wrong.status_code == 401
            text = (await c.get("/metrics")).text
        assert 'hynn_refusals_total{reason="session_rate"} 1.0' in text
        assert 'method="POST",model="",route="/sessions",status="429"} 1.0' in text

    asyncio.run(go())


def test_turns_serve_a_few_requests_of_a_key_at_once_and_queue_the_rest() -> None:
    import asyncio

    from service.quotas import Turns

    async def go() -> None:
        turns = Turns(per_key=2, waiting=1, shared_per_key=2)
        await turns.acquire("b")
        await turns.acquire("b")
        third = asyncio.create_task(turns.acquire("b"))  # waits for a turn
        await asyncio.sleep(0)
        assert not third.done()
        with pytest.raises(Refused) as refused:  # one waits already: the next is refused
            await turns.acquire("b")
        assert (refused.value.status, refused.value.reason) == (429, "in_flight")
        await asyncio.wait_for(turns.acquire("a"), 1.0)  # another key is not held up
        turns.release("b")
        await asyncio.wait_for(third, 1.0)
        for owner in ("b", "b", "a"):
            turns.release(owner)
        assert turns._keys == {}  # nothing kept for keys with nothing in flight

    asyncio.run(go())


def test_a_key_gets_one_turn_at_a_time_while_another_key_is_sending() -> None:
    import asyncio

    from service.quotas import SHARED_WINDOW_S, Turns

    now = [0.0]

    async def go() -> None:
        turns = Turns(per_key=4, waiting=8, shared_per_key=1, clock=lambda: now[0])
        for _ in range(4):  # alone: four at once
            await asyncio.wait_for(turns.acquire("b"), 1.0)
        await asyncio.wait_for(turns.acquire("a"), 1.0)  # a's first request is not held up
        turns.release("a")
        waiting = [asyncio.create_task(turns.acquire("b")) for _ in range(2)]
        for _ in range(3):  # b's four finish one by one: while a sends, b is served alone
            turns.release("b")
        await asyncio.sleep(0)
        assert not any(w.done() for w in waiting)
        turns.release("b")
        await asyncio.sleep(0)
        assert [w.done() for w in waiting] == [True, False]  # one turn, the oldest waiter's
        now[0] += SHARED_WINDOW_S + 0.1  # a has gone quiet: b has the worker to itself again
        turns.release("b")
        await asyncio.wait_for(waiting[1], 1.0)
        await asyncio.wait_for(turns.acquire("b"), 1.0)  # and more than one at once
        turns.release("b")
        turns.release("b")
        assert turns._keys == {}

    asyncio.run(go())


def test_a_cancelled_wait_gives_its_turn_on() -> None:
    import asyncio

    from service.quotas import Turns

    async def go() -> None:
        turns = Turns(per_key=1, waiting=4)
        await turns.acquire("b")
        gone, next_one = (asyncio.create_task(turns.acquire("b")) for _ in range(2))
        await asyncio.sleep(0)
        gone.cancel()  # a client that went away while waiting
        await asyncio.sleep(0)
        turns.release("b")
        await asyncio.wait_for(next_one, 1.0)
        turns.release("b")
        assert turns._keys == {}

    asyncio.run(go())


def test_held_refusals_hold_a_few_per_key_and_answer_the_rest_at_once() -> None:
    import asyncio

    from service.quotas import HeldRefusals

    async def go() -> None:
        held = HeldRefusals(hold_s=30.0, per_key=2)
        first = [asyncio.create_task(held.hold("b")) for _ in range(2)]
        await asyncio.sleep(0)
        assert not any(t.done() for t in first)  # both held
        await asyncio.wait_for(held.hold("b"), 1.0)  # the third: answered at once
        other = asyncio.create_task(held.hold("a"))  # another key has its own count
        await asyncio.sleep(0)
        assert not other.done()
        for task in (*first, other):
            task.cancel()
        await asyncio.gather(*first, other, return_exceptions=True)
        assert held._held == {}  # nothing kept once released
        await asyncio.wait_for(HeldRefusals(hold_s=0.0, per_key=2).hold("b"), 1.0)

    asyncio.run(go())


def test_a_refusal_from_the_gate_is_held_without_holding_up_other_keys() -> None:
    """A key over its rate waits ``refusal_hold_s`` for its 429; another key's request sent
    meanwhile is answered first."""
    import asyncio
    import time

    import httpx

    from service.app import create_app
    from service.settings import Settings
    from service.store.memory import MemorySessionStore

    settings = Settings(
        api_keys=["a:key-a", "b:key-b"],
        sessions_per_s_per_key=0.01,
        session_burst_per_key=1,
        refusal_hold_s=0.4,
    )
    a, b = {"X-API-Key": "key-a"}, {"X-API-Key": "key-b"}

    async def go() -> None:
        app = create_app(settings, MemorySessionStore())  # no models: creations end in 503
        transport = httpx.ASGITransport(app=app)
        async with httpx.AsyncClient(transport=transport, base_url="http://app") as c:
            assert (await c.post("/sessions", json={}, headers=b)).status_code == 503
            order: list[str] = []

            async def post(name: str, headers: dict[str, str]) -> int:
                r = await c.post("/sessions", json={}, headers=headers)
                order.append(name)
                return r.status_code

            start = time.monotonic()
            held = asyncio.create_task(post("b", b))
            holds = app.state.hynn.held_refusals
            for _ in range(10_000):  # until b's refusal is being held (no timing involved)
                if "b" in holds._held:
                    break
                await asyncio.sleep(0)
            assert "b" in holds._held
            assert await post("a", a) == 503  # a's own budget: read and served (no model)
            assert await held == 429
            assert time.monotonic() - start >= 0.4
        assert order == ["a", "b"]

    asyncio.run(go())
