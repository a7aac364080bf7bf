"""How the routes are declared, where FastAPI decides part of the cost of every request."""

from __future__ import annotations

import inspect
from collections.abc import Callable, Iterator
from typing import Any

from fastapi.dependencies.models import Dependant
from fastapi.routing import APIRoute

from service.routes import router


def _calls(dependant: Dependant) -> Iterator[Callable[..., Any]]:
    for sub in dependant.dependencies:
        if sub.call is not None:
            yield sub.call
        yield from _calls(sub)


def _is_async(call: Callable[..., Any]) -> bool:
    """A coroutine function, or an instance whose ``__call__`` is one (``APIKeyHeader``)."""
    if inspect.isfunction(call) or inspect.ismethod(call):
        return inspect.iscoroutinefunction(call)
    return inspect.iscoroutinefunction(type(call).__call__)


def test_every_route_and_dependency_is_async() -> None:
    """FastAPI runs a plain ``def`` endpoint or dependency in its threadpool: with the two sync
    dependencies /locate had, that hand-off cost more than the model (8 antennas: 1,123 ->
    1,870 frames/s once they were async, benchmarks/profile_service.py)."""
    routes = [r for r in router.routes if isinstance(r, APIRoute)]
    assert any(r.path == "/locate" for r in routes)
    for route in routes:
        assert _is_async(route.endpoint), route.path
        calls = _calls(route.dependant)
        sync = [getattr(c, "__name__", repr(c)) for c in calls if not _is_async(c)]
        assert not sync, f"{route.path} has sync dependencies {sync}"
