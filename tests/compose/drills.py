"""What the compose and the swarm drills share: the engine's client, the API keys, a route's
frames and the load that sends them through nginx (each on 127.0.0.1:8080, one at a time)."""

from __future__ import annotations

import os
import subprocess
import threading
import time
from pathlib import Path

import httpx
import numpy as np
import pytest

from csi.channel import ChannelModel
from csi.features import to_features
from csi.geometry import antenna_indices

ROOT = Path(__file__).resolve().parents[2]
DOCKER = os.environ.get("DOCKER", "docker")
URL = "http://127.0.0.1:8080"
FRAME_INTERVAL_S = 0.2
#: A new session's body (POST /sessions).
SESSION = {"array": "ULA", "n_antennas": 8}


def require_environment(*variables: str) -> None:
    """Fail unless docker/compose-test.sh set the variables (the secrets, the base images)."""
    for variable in ("HYNN_SECRETS_DIR", *variables):
        if not os.environ.get(variable):
            pytest.fail(f"{variable} is unset: run tests/compose through docker/compose-test.sh")


def docker(*args: str, timeout: float = 120.0) -> str:
    done = subprocess.run([DOCKER, *args], capture_output=True, text=True, timeout=timeout)
    if done.returncode != 0:
        raise AssertionError(f"docker {' '.join(args)} failed:\n{done.stderr[-2000:]}")
    return done.stdout


def logs(container: str) -> list[str]:
    """A container's log lines (the service logs JSON lines to stderr)."""
    done = subprocess.run([DOCKER, "logs", container], capture_output=True, text=True, timeout=60)
    return (done.stdout + done.stderr).splitlines()


def api_keys() -> dict[str, str]:
    """ID -> KEY, from the key file docker/compose-test.sh wrote (the locators' secret)."""
    path = Path(os.environ["HYNN_SECRETS_DIR"]) / "hynn_api_keys"
    return dict(line.split(":", 1) for line in path.read_text().split())


def route_frames(n_antennas: int = 8) -> list[np.ndarray]:
    """A straight route across a square, 60 frames of ``n_antennas`` of the ULA."""
    xy = np.stack([np.linspace(-1300.0, -400.0, 60), np.full(60, 1800.0)], axis=1)
    antennas = list(antenna_indices("ULA", n_antennas))
    return [to_features(h) for h in ChannelModel().csi(xy, np.random.default_rng(0))[:, antennas]]


def post_frame(
    frame: np.ndarray,
    timestamp: float,
    key: str,
    session: str | None = None,
    client: httpx.Client | None = None,
) -> httpx.Response:
    """One binary /locate through the proxy, not retried (the drills read the first answer);
    on ``client``'s connections when given."""
    params: dict[str, str | float] = {"timestamp": timestamp, "layout": "polar"}
    if session is not None:
        params["session_id"] = session
    return (client or httpx).post(
        f"{URL}/locate",
        params=params,
        content=frame.astype("<f4").tobytes(),
        headers={"Content-Type": "application/octet-stream", "X-API-Key": key},
        timeout=10.0,
    )


def new_session(key: str, n_antennas: int = 8) -> tuple[str, str]:
    """A session made through nginx (on whichever replica) for the ULA's model of
    ``n_antennas``: its id and model version."""
    body = {**SESSION, "n_antennas": n_antennas}
    r = httpx.post(f"{URL}/sessions", json=body, headers={"X-API-Key": key}, timeout=10.0)
    assert r.status_code == 201, r.text
    return r.json()["session_id"], r.json()["model_version"]


class Load(threading.Thread):
    """Frames through nginx, round robin over the sessions (more may join), until stopped;
    each frame is sent once (not retried) and a frame that is not answered 200 failed."""

    def __init__(self, key: str, frames: list[np.ndarray]) -> None:
        super().__init__(daemon=True)
        self.key, self.frames = key, frames
        self.sessions: dict[str, list[str]] = {}  # session -> its answers' versions
        self.routes: dict[str, list[np.ndarray]] = {}  # session -> its frames, when not ours
        self.sent, self.failed = 0, list[str]()
        self.done = threading.Event()

    def join_session(self, session: str, frames: list[np.ndarray] | None = None) -> None:
        """Send ``session`` frames too: ``frames`` (another model's), else the load's."""
        if frames is not None:
            self.routes = {**self.routes, session: frames}
        self.sessions = {**self.sessions, session: []}

    def run(self) -> None:
        with httpx.Client() as client:  # keep-alive to nginx; it picks a replica per request
            while not self.done.is_set():
                self._round(client)
                time.sleep(0.01)

    def _round(self, client: httpx.Client) -> None:
        for session, versions in self.sessions.items():
            n, frames = len(versions), self.routes.get(session, self.frames)
            frame = frames[n % len(frames)]
            self.sent += 1
            try:
                r = post_frame(frame, n * FRAME_INTERVAL_S, self.key, session, client)
            except httpx.HTTPError as exc:
                self.failed.append(f"{session}: {type(exc).__name__}: {exc}")
                continue
            if r.status_code != 200:
                self.failed.append(f"{session}: {r.status_code} {r.text}")
            else:
                versions.append(r.json()["model_version"])
