"""Fixtures and helpers shared by every part's tests: small synthetic stores made on the fly,
skipping (or, in CI, failing) where material is missing, and the one way to wait for something
(``eventually``)."""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

import pytest

from csi.store import CsiStore
from csi.synthesis import synthesise_store

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
#: Fixtures that start a process (a server, Redis, a browser) or train networks (``models_dir``:
#: the service tests' bundles): a test using one is ``slow``, whatever its file says, so
#: ``make test-fast`` stays the edit loop's tier and ``make test`` still runs everything.
SLOW_FIXTURES = frozenset(
    {
        "server",
        "server_factory",
        "redis_server",
        "hung_redis",
        "service_url",
        "browser",
        "tiny_bundle",
        "models_dir",
    }
)


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    for item in items:
        if SLOW_FIXTURES & set(getattr(item, "fixturenames", ())):
            item.add_marker(pytest.mark.slow)


T = TypeVar("T")


class NotInTime(AssertionError):
    """What ``eventually`` waited for did not come in time."""


def eventually(
    check: Callable[[], T | None],
    *,
    timeout_s: float,
    what: str,
    interval_s: float = 0.05,
    ignoring: tuple[type[Exception], ...] = (),
) -> T:
    """Call ``check`` until it returns something true, and return that; after ``timeout_s``
    fail naming ``what`` and the last value or error. Errors of the types in ``ignoring``
    (a server not listening yet) count as "not yet"; any other error fails at once, so a
    process that died is reported without waiting out the deadline. Inside an event loop,
    ``await asyncio.to_thread(eventually, ...)``: the loop's tasks run while it waits."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            value = check()
            last = f"last value {value!r}"
        except ignoring as exc:
            value, last = None, f"last error {type(exc).__name__}: {exc}"
        if value:
            return value
        if time.monotonic() >= deadline:
            raise NotInTime(f"{what}: not within {timeout_s:g} s ({last})")
        time.sleep(interval_s)


REAL_DATA = SHARED / "data" / "kuleuven-ultra-dense"


@pytest.fixture(scope="session")
def tiny_store(tmp_path_factory: pytest.TempPathFactory) -> CsiStore:
    """ULA store on a 50 mm grid of the four squares (2,704 positions, a few seconds)."""
    out = tmp_path_factory.mktemp("stores") / "ula-50mm"
    return synthesise_store(out, pitch_mm=50.0, seed=0)


def need(present: bool, what: str) -> None:
    """Skip a test whose material or tool (``what``, saying where it comes from) is absent;
    under ``CI``, where ``.ci/run`` provides everything, fail it instead, so that a check never
    goes missing silently."""
    if present:
        return
    if os.environ.get("CI"):
        pytest.fail(f"{what} is required in CI")
    pytest.skip(f"{what} is missing here")


@pytest.fixture
def real_data() -> Path:
    """The real KU Leuven sample files in ../shared."""
    need(REAL_DATA.is_dir(), f"the real KU Leuven samples ({REAL_DATA})")
    return REAL_DATA
