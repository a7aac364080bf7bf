"""The docker-compose topology, run for real, and its fault drills (``make compose-test``).

Deselected from ``make test`` (marker ``compose``): ``docker/compose-test.sh`` builds the images,
makes base-image stand-ins where Docker Hub cannot be reached, and runs this module. The host
talks to the proxy's loopback port only; every drill leaves two healthy replicas behind it.
"""

from __future__ import annotations

import os
import subprocess
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest

from csi.channel import ChannelModel
from csi.features import to_features
from csi.geometry import antenna_indices
from simulator_client.client import KalmanSpec, LocateClient

pytestmark = pytest.mark.compose

ROOT = Path(__file__).resolve().parents[2]
PROJECT = "hynn-compose-test"
COMPOSE = [
    "docker-compose",
    "--project-name",
    PROJECT,
    "-f",
    str(ROOT / "docker" / "docker-compose.yml"),
    "-f",
    str(ROOT / "docker" / "compose.test.yml"),
]
DOCKER = os.environ.get("DOCKER", "docker")
URL = "http://127.0.0.1:8080"
RESULTS = ROOT / "results" / "compose-test"
FRAME_INTERVAL_S = 0.2


def compose(*args: str, timeout: float = 600.0) -> str:
    done = subprocess.run(
        [*COMPOSE, *args], cwd=ROOT, capture_output=True, text=True, timeout=timeout
    )
    if done.returncode != 0:
        raise AssertionError(f"docker-compose {' '.join(args)} failed:\n{done.stderr[-3000:]}")
    return done.stdout


def docker(*args: str) -> str:
    done = subprocess.run([DOCKER, *args], capture_output=True, text=True, timeout=120)
    if done.returncode != 0:
        raise AssertionError(f"docker {' '.join(args)} failed:\n{done.stderr[-2000:]}")
    return done.stdout


def logs(container: str) -> list[str]:
    """A container's log lines (the service logs JSON lines to stderr)."""
    done = subprocess.run([DOCKER, "logs", container], capture_output=True, text=True, timeout=60)
    return (done.stdout + done.stderr).splitlines()


def locators() -> list[str]:
    """Ids of the running locator containers."""
    return compose("ps", "-q", "locator").split()


def address(container: str) -> str:
    return docker(
        "inspect", "-f", "{{range .NetworkSettings.Networks}}{{.IPAddress}}{{end}}", container
    ).strip()


def wait_healthy(n: int, timeout_s: float = 180.0) -> list[str]:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        ids = locators()
        states = [docker("inspect", "-f", "{{.State.Health.Status}}", c).strip() for c in ids]
        if len(ids) == n and all(s == "healthy" for s in states):
            return ids
        time.sleep(1.0)
    raise AssertionError(
        f"{n} healthy locators expected; have {list(zip(ids, states, strict=True))}"
    )


@pytest.fixture(scope="module")
def topology() -> Iterator[None]:
    for variable in ("HYNN_REDIS_PASSWORD", "HYNN_PYTHON_IMAGE", "HYNN_REDIS_IMAGE"):
        if not os.environ.get(variable):
            pytest.fail(f"{variable} is unset: run this module through docker/compose-test.sh")
    RESULTS.mkdir(parents=True, exist_ok=True)
    os.chown(RESULTS, 10001, 10001)  # the images run as uid 10001
    compose("down", "-v", "--remove-orphans")
    try:
        start = time.monotonic()
        compose("up", "-d", "--no-build", "proxy", timeout=1200)
        wait_healthy(2)
        with LocateClient(URL) as client:
            client.wait_ready(timeout_s=120)
        print(f"topology up in {time.monotonic() - start:.0f} s (training included)")
        yield
    except BaseException:
        print(compose("logs", "--tail", "80"))
        raise
    finally:
        compose("down", "-v", "--remove-orphans")


@pytest.fixture(scope="module")
def frames() -> list[np.ndarray]:
    """A straight 8-antenna route across a square, 60 frames."""
    xy = np.stack([np.linspace(-1300.0, -400.0, 60), np.full(60, 1800.0)], axis=1)
    csi = ChannelModel().csi(xy, np.random.default_rng(0))[:, list(antenna_indices("ULA", 8))]
    return [to_features(h) for h in csi]


def stream(
    client: LocateClient,
    session: str,
    frames: list[np.ndarray],
    t0: float = 0.0,
    during: tuple[int, object] | None = None,
) -> list[float]:
    """Post the frames in order; ``during`` = (index, action) runs the action in the background
    just before that frame. Returns each frame's round trip, s."""
    trips = []
    for i, f in enumerate(frames):
        if during is not None and i == during[0]:
            threading.Thread(target=during[1], daemon=True).start()  # type: ignore[arg-type]
        start = time.monotonic()
        client.locate(f, t0 + i * FRAME_INTERVAL_S, session_id=session)
        trips.append(time.monotonic() - start)
        time.sleep(0.02)
    return trips


def test_the_simulator_container_writes_the_report(topology: None) -> None:
    compose(
        "up", "--no-build", "--no-deps", "--exit-code-from", "simulator", "simulator", timeout=900
    )
    report = (RESULTS / "report.md").read_text()
    for text in ("Experiment 1 (TC1)", "Experiment 3 (TC3)", "Recovery time"):
        assert text in report


def test_losing_a_replica_mid_route_costs_no_frame(
    topology: None, frames: list[np.ndarray]
) -> None:
    seen = {address(c) for c in locators()}
    victim = locators()[0]
    with LocateClient(URL) as client:
        session = client.create_session(8, KalmanSpec.named("tuned"))
        trips = stream(client, session, frames, during=(20, lambda: docker("kill", victim)))
        info = client.session(session)
    assert info["frames"] == len(frames)  # every frame answered, none filtered twice
    slowest, median = max(trips) * 1000, float(np.median(trips)) * 1000
    print(f"replica killed: slowest frame {slowest:.0f} ms, median {median:.0f} ms")
    assert max(trips) < 5.0
    # A replica restarted as a new container, at a new address, is used again without
    # restarting nginx (it resolves the service name every few seconds).
    network = docker(
        "inspect", "-f", "{{range $k, $v := .NetworkSettings.Networks}}{{$k}}{{end}}", victim
    ).strip()
    docker("rm", victim)
    # Docker would hand the freed address straight back: a placeholder holds it meanwhile.
    placeholder = docker(
        "run", "-d", "--rm", "--network", network, os.environ["HYNN_REDIS_IMAGE"], "sleep", "300"
    ).strip()
    try:
        compose(
            "up",
            "-d",
            "--no-build",
            "--no-deps",
            "--scale",
            "locator=2",
            "--no-recreate",
            "locator",
        )
        newcomer = next(c for c in wait_healthy(2) if address(c) not in seen)
    finally:
        docker("rm", "-f", placeholder)
    print(f"new replica at {address(newcomer)} (earlier addresses: {sorted(seen)})")
    logs_before = len(logs(newcomer))
    with LocateClient(URL) as client:
        session = client.create_session(8, KalmanSpec.named("tuned"))
        stream(client, session, frames[:30])
    served = [line for line in logs(newcomer)[logs_before:] if "/locate" in line]
    assert served, "the new replica served no frame"


def test_a_redis_restart_costs_no_session(topology: None, frames: list[np.ndarray]) -> None:
    with LocateClient(URL) as client:
        session = client.create_session(8, KalmanSpec.named("tuned"))
        stream(client, session, frames[:20])
        compose("stop", "redis")
        away = httpx.post(
            f"{URL}/locate",
            params={"session_id": session, "timestamp": 20 * FRAME_INTERVAL_S, "layout": "polar"},
            content=frames[20].astype("<f4").tobytes(),
            headers={"Content-Type": "application/octet-stream"},
            timeout=10.0,
        )
        assert away.status_code == 503, away.text
        assert float(away.headers["Retry-After"]) > 0
        back = threading.Timer(3.0, lambda: compose("start", "redis"))
        back.start()
        trips = stream(client, session, frames[20:], t0=20 * FRAME_INTERVAL_S)
        back.join()
        info = client.session(session)
    print(f"redis away ~3 s: the waiting frame took {trips[0]:.1f} s")
    assert info["frames"] == len(frames)
    assert info["accepted"] + info["rejected"] == len(frames)
