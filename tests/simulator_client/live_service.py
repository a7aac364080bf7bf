"""``hynn serve`` for the client tests: a live server on loopback, or a failure with its log."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest

from simulator_client.local_server import ServerError, local_service


def serve(models: Path) -> Iterator[str]:
    """Yield the URL of ``hynn serve --models models`` on a free port; fail the test with the
    tail of its log when it cannot start (a generator: ``yield from`` it in a fixture)."""
    log = models.parent / "serve.log"
    try:
        with local_service(models, log=log) as (url, _pid):
            yield url
    except ServerError as exc:
        pytest.fail(f"{exc}:\n{log.read_text()[-3000:]}")
