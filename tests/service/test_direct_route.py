"""``DirectRoute`` and ``DirectDispatch``: the same answers as FastAPI's own route, errors
handled as Starlette handles them, and no dependency it cannot honour.

The parity test runs one set of requests, in process (``httpx.ASGITransport``), through the app
as built (``/locate`` and ``/locate/batch`` served by ``DirectDispatch``) and through the same
app built with ``direct_routes=False`` (FastAPI's ``APIRoute``), and compares status codes and
bodies.
"""

from __future__ import annotations

import asyncio
from collections.abc import Awaitable, Callable
from pathlib import Path
from typing import Annotated, Any

import msgpack
import numpy as np
import pytest
from fastapi import APIRouter, Depends, FastAPI, HTTPException, Request, Response
from fastapi.routing import APIRoute
from httpx import ASGITransport, AsyncClient

from service.api.direct_route import DirectDispatch, DirectRoute
from tests.service.conftest import in_process
from tests.service.frames import csi_json, features_bytes, frames_at, straight_route_mm

HYNN, KNN8, KNN16 = "ula-8", "ula-8-knn", "ula-16-knn"
HERE = np.array([[-800.0, 1800.0]])
OCTET = {"content-type": "application/octet-stream"}
KEY = {"X-API-Key": "alpha"}

Call = tuple[str, str, dict[str, Any]]


def _stateless_calls() -> list[Call]:
    h8, h16 = frames_at(HERE, 8)[0], frames_at(HERE, 16)[0]
    good = csi_json(h8)
    nan = {"modulus": good["modulus"], "argument": [row[:] for row in good["argument"]]}
    nan["argument"][1][2] = float("nan")
    route = frames_at(straight_route_mm((-1300.0, 1300.0), (50.0, 30.0), 4), 16, seed=3)
    frames = [{"timestamp": 0.1 * i, "csi": csi_json(f)} for i, f in enumerate(route)]
    post = "POST"
    return [
        (post, "/locate", {"json": {"model": HYNN, "csi": good}}),
        (post, "/locate", {"json": {"model": HYNN, "csi": csi_json(h8, "cartesian")}}),
        (post, "/locate", {"json": {"csi": csi_json(h16)}}),  # chosen by antenna count
        (post, "/locate", {"json": {"csi": good}}),  # 409: two 8-antenna models
        (
            post,
            "/locate",
            {
                "content": msgpack.packb({"model": KNN8, "csi": good}),
                "headers": {"content-type": "application/msgpack"},
            },
        ),
        (
            post,
            "/locate",
            {"content": features_bytes(h8), "params": {"model": HYNN}, "headers": OCTET},
        ),
        (post, "/locate/batch", {"json": {"model": KNN16, "frames": frames}}),
        (
            post,
            "/locate/batch",
            {
                "content": features_bytes(route),
                "params": {"model": KNN16, "timestamps": "0,0.1,0.2,0.3"},
                "headers": OCTET,
            },
        ),
        (post, "/locate", {"json": {"model": HYNN, "csi": csi_json(h16)}}),  # 422 antennas
        (
            post,
            "/locate",
            {
                "content": msgpack.packb({"model": HYNN, "csi": nan}),
                "headers": {"content-type": "application/msgpack"},
            },
        ),
        (post, "/locate", {"content": b"x", "headers": {"content-type": "text/plain"}}),  # 415
        (post, "/locate", {"json": {"model": "ula-99", "csi": good}}),  # 404
        (post, "/locate", {"json": {"session_id": "nope", "csi": good}}),  # 404
        (post, "/locate", {"content": b"{", "headers": {"content-type": "application/json"}}),
        (post, "/locate", {"content": b"", "headers": {"content-type": "application/json"}}),
        (post, "/locate", {"content": b"\0" * (9 * 1024 * 1024), "headers": OCTET}),  # 413
        (
            post,
            "/locate",
            {"content": b"\0" * 1600, "params": {"model": HYNN, "layout": "x"}, "headers": OCTET},
        ),
        (post, "/locate/batch", {"json": {"model": HYNN, "frames": []}}),
        (post, "/locate/batch", {"json": {"model": KNN16, "frames": frames[::-1]}}),  # order
        ("GET", "/locate", {}),  # 405 from the APIRoute in both apps
        ("PUT", "/locate/batch", {}),
    ]


_VARYING = ("latency_ms", "session_id", "created_at")


def _normalised(status: int, body: Any) -> tuple[int, Any]:
    """Drop what differs between any two calls: timings, session ids and creation times."""
    if isinstance(body, dict):
        body = {
            k: v for k, v in body.items() if k not in ("latency_ms", "session_id", "created_at")
        }
    return status, body


async def _answers(client: AsyncClient, calls: list[Call]) -> list[tuple[int, Any]]:
    out = []
    for method, path, kw in calls:
        r = await client.request(method, path, **kw)
        is_json = r.headers.get("content-type", "").startswith("application/json")
        out.append(_normalised(r.status_code, r.json() if is_json else r.text))
    return out


async def _session_answers(client: AsyncClient) -> list[tuple[int, Any]]:
    """A filtered session: frames one by one and as a batch, an old frame, other keys."""
    body = {"model": KNN16, "kalman": {"reinit_after": 2}}
    sid = (await client.post("/sessions", json=body)).json()["session_id"]
    h = frames_at(straight_route_mm((-1300.0, 1400.0), (40.0, 20.0), 6), 16, seed=7)
    frames = [{"timestamp": 0.1 * i, "csi": csi_json(f)} for i, f in enumerate(h)]
    last = {"session_id": sid, **frames[5]}
    calls: list[Call] = [
        ("POST", "/locate", {"json": {"session_id": sid, **f}}) for f in frames[:3]
    ]
    calls += [
        ("POST", "/locate/batch", {"json": {"session_id": sid, "frames": frames[3:]}}),
        ("POST", "/locate", {"json": {"session_id": sid, **frames[0]}}),  # 409: older
        ("POST", "/locate", {"json": {**last, "model": HYNN}}),  # 422: not the session's model
        ("POST", "/locate", {"json": last, "headers": {"X-API-Key": "beta"}}),  # 403 with keys
        ("POST", "/locate", {"json": last, "headers": {"X-API-Key": "x"}}),  # 401 with keys
    ]
    out = await _answers(client, calls)
    info = await client.get(f"/sessions/{sid}")
    out.append(_normalised(info.status_code, info.json()))
    return out


async def _metrics_lines(client: AsyncClient) -> list[str]:
    text = (await client.get("/metrics", headers=KEY)).text
    return sorted(line for line in text.splitlines() if line.startswith("hynn_http_requests"))


def _dispatches_directly(app: FastAPI) -> bool:
    return any(m.cls is DirectDispatch for m in app.user_middleware)


def test_direct_routes_answer_as_fastapi_routes(models_dir: Path) -> None:
    async def answers(direct: bool, api_keys: list[str]) -> list[Any]:
        async with in_process(models_dir, api_keys=api_keys, direct_routes=direct) as (app, c):
            assert _dispatches_directly(app) is direct
            c.headers.update(KEY if api_keys else {})
            out: list[Any] = await _answers(c, _stateless_calls())
            out += await _session_answers(c)
            out.append(await _metrics_lines(c))  # the same labels, route templates too
            return out

    for keys in ([], ["alpha", "beta"]):
        direct = asyncio.run(answers(True, keys))
        fastapi = asyncio.run(answers(False, keys))
        assert len(direct) == len(fastapi)
        for i, (ours, theirs) in enumerate(zip(direct, fastapi, strict=True)):
            assert ours == theirs, (keys, i)
        statuses = {answer[0] for answer in direct[:-1]}
        assert {200, 404, 405, 413, 415, 422, 409} <= statuses
        if keys:
            assert {401, 403} <= statuses


def test_an_unexpected_error_is_the_same_500_on_both_paths(models_dir: Path) -> None:
    async def answer(direct: bool) -> tuple[int, Any]:
        async with in_process(models_dir, direct_routes=direct) as (app, client):

            async def broken(features: np.ndarray) -> np.ndarray:
                raise RuntimeError("the model broke")

            app.state.hynn.models.find(KNN16).batcher.predict = broken
            h = frames_at(HERE, 16)[0]
            r = await client.post("/locate", json={"model": KNN16, "csi": csi_json(h)})
            return r.status_code, r.json()

    assert (
        asyncio.run(answer(True))
        == asyncio.run(answer(False))
        == (
            500,
            {"detail": "internal error (logged)"},
        )
    )


# --- the solver on its own -------------------------------------------------------------------


async def _dep_calls(request: Request) -> list[str]:
    calls: list[str] = getattr(request.state, "calls", [])
    request.state.calls = calls
    calls.append("dep")
    return calls


async def _one(calls: Annotated[list[str], Depends(_dep_calls)]) -> int:
    return len(calls)


async def _two(calls: Annotated[list[str], Depends(_dep_calls)]) -> int:
    return len(calls) * 10


def _app(endpoint: Callable[..., Awaitable[Response]]) -> tuple[FastAPI, APIRoute]:
    router = APIRouter()
    router.post("/x")(endpoint)
    route = router.routes[0]
    assert isinstance(route, APIRoute)
    app = FastAPI()
    app.router.routes.append(DirectRoute(route))
    return app, route


def _post(app: FastAPI) -> tuple[int, str]:
    async def go() -> tuple[int, str]:
        transport = ASGITransport(app=app, raise_app_exceptions=False)
        async with AsyncClient(transport=transport, base_url="http://t") as c:
            r = await c.post("/x")
            return r.status_code, r.text

    return asyncio.run(go())


async def _three_users(
    request: Request,
    a: Annotated[int, Depends(_one)],
    b: Annotated[int, Depends(_two)],
    calls: Annotated[list[str], Depends(_dep_calls)],
) -> Response:
    return Response(f"{a},{b},{len(calls)},{request.method}")


async def _seven() -> int:
    return 7


async def _plain() -> Response:
    return Response("direct")


def test_solver_supplies_nested_dependencies_once_per_request_and_honours_overrides() -> None:
    app, _ = _app(_three_users)
    assert _post(app) == (200, "1,10,1,POST")  # _dep_calls ran once for three users
    app.dependency_overrides[_two] = _seven
    assert _post(app) == (200, "1,7,1,POST")
    app.dependency_overrides.clear()  # the plan without overrides again
    assert _post(app) == (200, "1,10,1,POST")


def _sync_dep() -> int:
    return 1


async def _gen_dep() -> Any:
    yield 1


async def _with_query(q: int) -> Response:
    return Response()


async def _with_sync(v: Annotated[int, Depends(_sync_dep)]) -> Response:
    return Response()


async def _with_gen(v: Annotated[int, Depends(_gen_dep)]) -> Response:
    return Response()


async def _returns_dict() -> dict[str, int]:
    return {}


@pytest.mark.parametrize("endpoint", [_with_query, _with_sync, _with_gen, _returns_dict])
def test_solver_refuses_what_it_cannot_supply(endpoint: Callable[..., Any]) -> None:
    with pytest.raises(TypeError):
        _app(endpoint)


def test_other_methods_fall_through_to_the_api_route() -> None:
    app, route = _app(_plain)
    direct = app.router.routes[-1]
    assert isinstance(direct, DirectRoute)
    scope = {"type": "http", "method": "GET", "path": "/x", "root_path": ""}
    assert direct.matches(scope)[0].name == "NONE"
    scope["method"] = "POST"
    match, child = direct.matches(scope)
    assert match.name == "FULL" and child["route"] is route


# --- the dispatcher on its own ---------------------------------------------------------------


class _Base(Exception):
    pass


class _Derived(_Base):
    pass


def _dispatching_app(endpoint: Callable[..., Awaitable[Response]]) -> FastAPI:
    """``POST /x`` through ``DirectDispatch``; handlers installed after it, as the app does."""
    router = APIRouter()
    router.post("/x")(endpoint)
    route = router.routes[0]
    assert isinstance(route, APIRoute)
    app = FastAPI()
    app.include_router(router)
    app.add_middleware(DirectDispatch, routes=[DirectRoute(route)], handlers=app.exception_handlers)

    async def base(_: Request, exc: Exception) -> Response:
        return Response(f"base:{type(exc).__name__}", 400)

    def teapot(_: Request, exc: Exception) -> Response:  # a sync handler, as Starlette allows
        return Response("teapot", 418)

    async def everything(_: Request, exc: Exception) -> Response:
        return Response("server", 500)

    app.add_exception_handler(_Base, base)
    app.add_exception_handler(418, teapot)
    app.add_exception_handler(Exception, everything)
    return app


def _raising(exc: Exception) -> Callable[..., Awaitable[Response]]:
    async def endpoint() -> Response:
        raise exc

    return endpoint


@pytest.mark.parametrize(
    ("exc", "answer"),
    [
        (_Derived(), (400, "base:_Derived")),  # by class hierarchy
        (_Base(), (400, "base:_Base")),
        (HTTPException(418), (418, "teapot")),  # a status handler first
        (HTTPException(404, "gone"), (404, '{"detail":"gone"}')),  # FastAPI's own handler
        (RuntimeError("boom"), (500, "server")),  # left to ServerErrorMiddleware
    ],
)
def test_dispatch_picks_the_handler_starlette_picks(
    exc: Exception, answer: tuple[int, str]
) -> None:
    assert _post(_dispatching_app(_raising(exc))) == answer


def test_dispatch_serves_the_route_itself_and_passes_the_rest_through() -> None:
    async def where(request: Request) -> Response:  # FastAPI's exit-stack middleware sets this
        return Response(str("fastapi_middleware_astack" in request.scope))

    app = _dispatching_app(where)
    assert _post(app) == (200, "False")  # served ahead of the ExceptionMiddleware and router

    async def go() -> tuple[int, str]:
        async with AsyncClient(transport=ASGITransport(app=app), base_url="http://t") as c:
            r = await c.get("/x")
            return r.status_code, r.headers.get("allow", "")

    assert asyncio.run(go()) == (405, "POST")  # the APIRoute answers other methods
