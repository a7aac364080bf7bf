"""Start ``hynn serve`` as a child process on 127.0.0.1, wait for /readyz, always stop it.

The demo and the load test talk to the service the way a robot does, over HTTP, so they run it
as a separate process (never importing it); this is the one place that knows how.
"""

from __future__ import annotations

import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path


class ServerError(RuntimeError):
    """The service exited or did not become ready."""


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def poll_ready(probe: Callable[[], str | None], timeout_s: float, poll_s: float) -> str | None:
    """Call ``probe`` every ``poll_s`` until it answers None (``/readyz`` said 200) or
    ``timeout_s`` has passed; None once ready, else the probe's last reason why not. The one
    readiness loop of the package: this module's urllib probe and ``LocateClient``'s use it."""
    deadline = time.monotonic() + timeout_s
    last: str | None = "no answer"
    while time.monotonic() < deadline:
        last = probe()
        if last is None:
            return None
        time.sleep(poll_s)
    return last


def wait_ready(url: str, process: subprocess.Popen[bytes], timeout_s: float = 180.0) -> None:
    """Poll ``/readyz`` until it answers 200 (every bundle loaded and warmed up)."""

    def probe() -> str | None:
        if process.poll() is not None:
            raise ServerError(f"the service exited with code {process.returncode}")
        try:
            with urllib.request.urlopen(url + "/readyz", timeout=2) as response:
                return None if response.status == 200 else f"HTTP {response.status}"
        except (urllib.error.URLError, OSError) as exc:
            return str(exc)

    if poll_ready(probe, timeout_s, 0.25) is not None:
        raise ServerError(f"the service was not ready within {timeout_s:.0f} s")


@contextmanager
def local_service(
    models: Path,
    *,
    port: int = 0,
    extra_args: Sequence[str] = (),
    log: Path | None = None,
) -> Iterator[tuple[str, int]]:
    """Run ``hynn serve --models MODELS`` on 127.0.0.1; yield (URL, pid); stop it on any exit."""
    port = port or free_port()
    command = [
        sys.executable,
        "-m",
        "hynn",
        "serve",
        "--models",
        str(models),
        "--host",
        "127.0.0.1",
        "--port",
        str(port),
        *extra_args,
    ]
    if log is not None:
        log.parent.mkdir(parents=True, exist_ok=True)
    with open(log, "wb") if log is not None else open("/dev/null", "wb") as sink:
        process = subprocess.Popen(command, stdout=sink, stderr=subprocess.STDOUT)
        url = f"http://127.0.0.1:{port}"
        try:
            wait_ready(url, process)
            yield url, process.pid
        finally:
            process.terminate()
            try:
                process.wait(timeout=15)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait()
