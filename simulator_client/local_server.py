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
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path


class ServerError(RuntimeError):
    """The service exited or did not become ready."""


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def wait_ready(url: str, process: subprocess.Popen[bytes], timeout_s: float = 180.0) -> None:
    """Poll ``/readyz`` until it answers 200 (every bundle loaded and warmed up)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if process.poll() is not None:
            raise ServerError(f"the service exited with code {process.returncode}")
        try:
            with urllib.request.urlopen(url + "/readyz", timeout=2) as response:
                if response.status == 200:
                    return
        except (urllib.error.URLError, OSError):
            pass
        time.sleep(0.25)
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
