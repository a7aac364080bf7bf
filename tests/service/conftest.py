"""Service test fixtures: real bundles, a real uvicorn on loopback (``hynn serve``), real Redis."""

from __future__ import annotations

import asyncio
import os
import shutil
import socket
import subprocess
import sys
from collections.abc import AsyncIterator, Callable, Iterator
from contextlib import asynccontextmanager, contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import orjson
import pytest
from fastapi import FastAPI
from fastapi.testclient import TestClient

from csi.store import CsiStore
from service.store.records import SessionStore
from tests.conftest import NotInTime, eventually, need
from tests.service.bundles import write_knn_bundle

ROOT = Path(__file__).resolve().parents[2]
STARTUP_S = 60.0


def events(response: httpx.Response) -> Iterator[tuple[str, Any]]:
    """The Server-Sent Events of a streamed response (the live map's feed), as (name, JSON
    payload)."""
    name = None
    for line in response.iter_lines():
        if line.startswith("event: "):
            name = line[7:]
        elif line.startswith("data: "):
            assert name is not None
            yield name, orjson.loads(line[6:])
            name = None


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture(scope="session")
def models_dir(tiny_store: CsiStore, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Three bundles: a real tiny HyNN (8 ULA antennas, polar, fp32 + int8, 2 epochs) and two
    k-NN fingerprinting graphs (8 and 16 antennas, cartesian) accurate enough for route tests.
    """
    from model_export.pipeline import train_bundle

    root = tmp_path_factory.mktemp("models")
    train_bundle(tiny_store, 8, root, profile="tiny", epochs=2, progress=False)  # -> root/ula-8
    for n in (8, 16):
        write_knn_bundle(tiny_store, n, root / f"ula-{n}-knn")
    return root


@dataclass
class Server:
    url: str
    process: subprocess.Popen[bytes]
    log: Path

    def client(self, **kw: object) -> httpx.Client:
        return httpx.Client(base_url=self.url, timeout=30.0, **kw)  # type: ignore[arg-type]

    def stop(self) -> None:
        if self.process.poll() is None:
            self.process.terminate()
            try:
                self.process.wait(10)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait(5)


def start_server(
    models: Path,
    log: Path,
    *args: str,
    env: dict[str, str] | None = None,
    probe: str = "/readyz",
) -> Server:
    """``hynn serve`` on a free loopback port; returns once ``probe`` (/readyz) answers 200."""
    port = free_port()
    cmd = [sys.executable, "-m", "service.cli", "serve", "--models", str(models)]
    cmd += ["--host", "127.0.0.1", "--port", str(port), "--threads", "1", *args]
    full_env = {**os.environ, **(env or {})}
    with log.open("ab") as out:
        proc = subprocess.Popen(cmd, cwd=ROOT, stdout=out, stderr=subprocess.STDOUT, env=full_env)
    server = Server(f"http://127.0.0.1:{port}", proc, log)

    def ready() -> bool:
        if proc.poll() is not None:
            raise RuntimeError(f"server exited {proc.returncode}: {log.read_text()[-3000:]}")
        return httpx.get(f"{server.url}{probe}", timeout=2.0).status_code == 200

    try:
        eventually(
            ready,
            timeout_s=STARTUP_S,
            what=f"{probe} answering 200",
            interval_s=0.2,
            ignoring=(httpx.TransportError,),
        )
    except NotInTime:
        server.stop()
        raise RuntimeError(
            f"server not ready in {STARTUP_S} s: {log.read_text()[-3000:]}"
        ) from None
    return server


ServerFactory = Callable[..., Server]


def serve_cli(*args: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    """``hynn serve ARGS`` run to its end (a refused configuration exits at once)."""
    return subprocess.run(
        [sys.executable, "-m", "service.cli", "serve", *args],
        env={**os.environ, **(env or {})},
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )


@pytest.fixture
def server_factory(models_dir: Path, tmp_path: Path) -> Iterator[ServerFactory]:
    """Start servers with extra flags and ``HYNN_*`` variables (``env``); ``api_keys`` go in
    a keys file (``--api-keys-file``: keys never appear on a command line). All are stopped at
    the end of the test."""
    started: list[Server] = []

    def make(
        *args: str,
        models: Path | None = None,
        probe: str = "/readyz",
        env: dict[str, str] | None = None,
        api_keys: list[str] | None = None,
    ) -> Server:
        log = tmp_path / f"server-{len(started)}.log"
        if api_keys is not None:
            keys = tmp_path / f"api-keys-{len(started)}"
            keys.write_text("".join(f"{k}\n" for k in api_keys))
            args = (*args, "--api-keys-file", str(keys))
        s = start_server(models or models_dir, log, *args, env=env, probe=probe)
        started.append(s)
        return s

    yield make
    for s in started:
        s.stop()


@pytest.fixture(scope="module")
def server(models_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    """One default server (memory sessions, micro-batching) shared by a module's tests."""
    s = start_server(models_dir, tmp_path_factory.mktemp("logs") / "server.log")
    yield s
    s.stop()


@dataclass
class Redis:
    url: str
    process: subprocess.Popen[bytes]


def start_redis(tmp: Path, port: int | None = None, appendonly: bool = False) -> Redis:
    """A redis-server on loopback (a free port unless given), data in ``tmp``."""
    exe = shutil.which("redis-server")
    need(exe is not None, "redis-server (apt-get install -y redis-server)")
    assert exe is not None
    port = port or free_port()
    proc = subprocess.Popen(
        [
            exe,
            "--port",
            str(port),
            "--bind",
            "127.0.0.1",
            "--save",
            "",
            "--appendonly",
            "yes" if appendonly else "no",
            "--dir",
            str(tmp),
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )

    def pong() -> bool:
        with socket.create_connection(("127.0.0.1", port), timeout=0.5) as s:
            s.sendall(b"PING\r\n")
            return s.recv(16).startswith(b"+PONG")

    try:
        eventually(pong, timeout_s=10, what="redis-server answering PING", ignoring=(OSError,))
    except NotInTime:
        proc.kill()
        raise RuntimeError("redis-server did not start") from None
    return Redis(f"redis://127.0.0.1:{port}/0", proc)


@pytest.fixture
def redis_server(tmp_path: Path) -> Iterator[Redis]:
    """A private redis-server on a free loopback port, stopped after the test."""
    r = start_redis(tmp_path)
    yield r
    r.process.terminate()
    r.process.wait(10)


@asynccontextmanager
async def in_process(
    models: Path, store: SessionStore | None = None, **settings: Any
) -> AsyncIterator[tuple[FastAPI, httpx.AsyncClient]]:
    """An app in this process, its lifespan entered and its models loaded, and a client for it."""
    from service.app import create_app
    from service.settings import Settings

    app = create_app(Settings(models=models, intra_op_threads=1, **settings), store)
    async with app.router.lifespan_context(app):
        state = app.state.hynn
        await asyncio.to_thread(
            eventually,
            lambda: state.ready or state.load_error,
            timeout_s=30.0,
            what="the models loaded",
        )
        assert state.ready, state.load_error
        transport = httpx.ASGITransport(app=app, raise_app_exceptions=False)
        async with httpx.AsyncClient(transport=transport, base_url="http://app") as client:
            yield app, client


@contextmanager
def loaded_client(app: FastAPI, **kw: Any) -> Iterator[TestClient]:
    """A ``TestClient`` of ``app`` (its lifespan entered) once its models are loaded."""
    with TestClient(app, **kw) as client:
        state = app.state.hynn
        eventually(
            lambda: state.ready or state.load_error, timeout_s=STARTUP_S, what="the models loaded"
        )
        assert app.state.hynn.ready, app.state.hynn.load_error
        yield client
