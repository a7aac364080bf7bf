"""The topology as a Docker Swarm stack (``docker/stack.yml``) on a one-node swarm, and its
rolling upgrades under load (``make compose-test``, after the compose drills).

The bundles reach the replicas in an image: the runtime image with the bundles in /models,
one tag per set of bundles. ``docker service update --image`` replaces the replicas one at a
time, each new one healthy (``/readyz``) before an old one stops; one that does not get healthy
rolls the service back. The module trains tiny bundles, builds three such images (the trained
bundles; a new version of ula-64, carrying the trained ones in /models/.previous for the
sessions pinned to them; a broken ula-64), deploys the stack and removes it, its
images and volumes at the end, and leaves the swarm when it joined it. The first test, the stack
file against the compose file, needs no engine (``make test`` runs it).
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
import yaml

from csi.bundle import BundleManifest
from tests.compose.drills import (
    DOCKER,
    FRAME_INTERVAL_S,
    ROOT,
    URL,
    Load,
    api_keys,
    docker,
    logs,
    new_session,
    post_frame,
    require_environment,
    route_frames,
)
from tests.conftest import eventually

STACK = "hynn-swarm-test"
STACK_FILE = ROOT / "docker" / "stack.yml"
COMPOSE_FILE = ROOT / "docker" / "docker-compose.yml"
LOCATOR = f"{STACK}_locator"
#: The bundle images' tags (removed at the end).
IMAGES = {name: f"hynn-locate:swarm-test-{name}" for name in ("trained", "new", "broken")}
#: The compose drills' trainer (tiny bundles for 8 and 64 antennas into /models).
TEST_OVERRIDE = ROOT / "docker" / "compose.test.yml"
#: The services both files define, and the keys that must agree (what runs, as whom, on what).
SHARED_KEYS = ("image", "entrypoint", "command", "environment", "user", "secrets", "read_only")


def test_the_stack_runs_the_compose_files_services() -> None:
    """The stack file's services run what the compose file's do, with the same secrets and the
    same files (there a bind mount, here a swarm config), and their healthchecks agree."""
    compose = yaml.safe_load(COMPOSE_FILE.read_text())
    stack = yaml.safe_load(STACK_FILE.read_text())
    for name, service in stack["services"].items():
        theirs = compose["services"][name]
        for key in SHARED_KEYS:
            if key == "image" and name == "locator":
                continue  # here the bundle image, there the runtime image and a volume
            assert service.get(key) == theirs.get(key), (name, key)
        assert service["cap_drop"] == theirs["cap_drop"], name
        if "healthcheck" in theirs:
            assert service["healthcheck"]["test"] == theirs["healthcheck"]["test"], name
        binds = dict(
            reversed(v.split(":")[:2]) for v in theirs.get("volumes", []) if v.startswith("./")
        )
        for config in service.get("configs", []):
            file = stack["configs"][config["source"]]["file"]
            folder = next(t for t in binds if config["target"].startswith(t))
            assert file == binds[folder] + config["target"][len(folder) :], (name, config)
    for secret, declared in stack["secrets"].items():
        assert declared["file"].rsplit("/", 1)[-1] == secret
        assert secret in compose["secrets"]


def service(*names: str) -> Any:
    """``docker service inspect``, parsed: one service's spec and update status."""
    return json.loads(docker("service", "inspect", *names))


def running_tasks() -> list[dict[str, str]]:
    """The locator's tasks that are running: image and state, one dict each."""
    out = docker(
        "service", "ps", LOCATOR, "--filter", "desired-state=running",
        "--format", "{{json .}}",
    )  # fmt: skip
    return [json.loads(line) for line in out.splitlines()]


def stack_containers() -> list[str]:
    return docker("ps", "-aq", "--filter", f"label=com.docker.stack.namespace={STACK}").split()


def deploy(image: str) -> None:
    done = subprocess.run(
        [DOCKER, "stack", "deploy", "--resolve-image", "never", "-c", str(STACK_FILE), STACK],
        env={**os.environ, "HYNN_LOCATOR_IMAGE": image},
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 0, done.stderr


def build_bundle_image(bundles: Path, tag: str) -> None:
    """The runtime image with ``bundles``' folders in /models (docs/deployment.md, "Beyond one
    host")."""
    dockerfile = bundles.parent / f"{tag.rsplit('-', 1)[-1]}.Dockerfile"
    dockerfile.write_text("FROM hynn-locate:runtime\nCOPY --chown=10001:10001 . /models/\n")
    docker("build", "--quiet", "-t", tag, "-f", str(dockerfile), str(bundles), timeout=300)


def make_bundle_images(work: Path) -> None:
    """Train the compose drills' tiny bundles, then an image of them, of a new version of
    ula-64 (its manifest declaring one) with the trained set as its previous versions, and of a
    broken ula-64 (a graph failing its checksum)."""
    trained = work / "trained"
    trained.mkdir()
    os.chown(trained, 10001, 10001)  # the train image runs as uid 10001
    train = yaml.safe_load(TEST_OVERRIDE.read_text())["services"]["trainer"]["command"]
    docker(
        "run", "--rm", "-v", f"{trained}:/models", "--tmpfs", "/data:size=1g,uid=10001,gid=10001",
        "--tmpfs", "/tmp:exec,size=1g", "--tmpfs", "/home/hynn:size=64m", "hynn-locate:train",
        *train, timeout=900,
    )  # fmt: skip
    build_bundle_image(trained, IMAGES["trained"])
    new, broken = work / "new", work / "broken"
    for folder in (new, broken):
        shutil.copytree(trained, folder)
    dataclasses.replace(
        BundleManifest.load(new / "ula-64"), version=f"swarm-{int(time.time())}"
    ).write(new / "ula-64")
    shutil.copytree(trained, new / ".previous" / "trained")
    build_bundle_image(new, IMAGES["new"])
    graph = broken / "ula-64" / "model.onnx"
    graph.write_bytes(graph.read_bytes()[:-64] + bytes(64))
    build_bundle_image(broken, IMAGES["broken"])


def wait_locators(image: str, timeout_s: float = 240.0) -> None:
    """Two running locator tasks of ``image``, healthy, and ready through nginx."""

    def converged() -> bool:
        tasks = running_tasks()
        states = [(t["Image"], t["CurrentState"].split()[0]) for t in tasks]
        if states != [(image, "Running")] * 2:
            raise AssertionError(f"tasks {states}")
        return httpx.get(f"{URL}/readyz", timeout=5.0).status_code == 200

    eventually(
        converged,
        timeout_s=timeout_s,
        what=f"two ready locators of {image}",
        interval_s=1.0,
        ignoring=(AssertionError, httpx.HTTPError),
    )


@pytest.fixture(scope="module")
def swarm(tmp_path_factory: pytest.TempPathFactory) -> Iterator[None]:
    require_environment("HYNN_REDIS_IMAGE", "HYNN_NGINX_IMAGE", "HYNN_PROMETHEUS_IMAGE")
    joined = docker("info", "-f", "{{.Swarm.LocalNodeState}}").strip() != "active"
    if joined:
        docker("swarm", "init", "--advertise-addr", "127.0.0.1")
    try:
        start = time.monotonic()
        make_bundle_images(tmp_path_factory.mktemp("bundles"))
        print(f"bundle images built in {time.monotonic() - start:.0f} s (training included)")
        start = time.monotonic()
        deploy(IMAGES["trained"])
        wait_locators(IMAGES["trained"])
        print(f"stack up in {time.monotonic() - start:.0f} s")
        yield
    except BaseException:
        for name in ("locator", "proxy", "redis"):
            command = [DOCKER, "service", "logs", "--raw", "--tail", "40", f"{STACK}_{name}"]
            done = subprocess.run(command, capture_output=True, text=True, timeout=60)
            print(done.stdout + done.stderr)
        raise
    finally:
        remove_stack(joined)


def remove_stack(leave: bool) -> None:
    """The stack, its volumes and the bundle images gone; the swarm left when ``leave``."""
    subprocess.run([DOCKER, "stack", "rm", STACK], capture_output=True, timeout=120)
    eventually(
        lambda: (
            not stack_containers() and STACK not in docker("network", "ls", "--format", "{{.Name}}")
        ),
        timeout_s=120,
        what="the stack's containers and network removed",
        interval_s=1.0,
    )
    volumes = docker("volume", "ls", "-q", "--filter", f"label=com.docker.stack.namespace={STACK}")
    if volumes.split():
        docker("volume", "rm", *volumes.split())
    subprocess.run([DOCKER, "rmi", *IMAGES.values()], capture_output=True, timeout=120)
    if leave:
        docker("swarm", "leave", "--force")
        # The bridge swarm made for its containers' outside traffic, left behind by the leave.
        subprocess.run([DOCKER, "network", "rm", "docker_gwbridge"], capture_output=True)


def current_versions(model: str, tries: int = 12) -> set[str]:
    """The versions of ``model`` that ``GET /models`` names current, asked through nginx
    ``tries`` times (each request on a new connection: every replica and worker answers)."""
    key, found = api_keys()["fleet-a"], set()
    for _ in range(tries):
        listed = httpx.get(f"{URL}/models", headers={"X-API-Key": key}, timeout=10.0).json()
        found |= {m["version"] for m in listed if m["model_id"] == model and m["current"]}
    return found


def update(image: str) -> subprocess.CompletedProcess[str]:
    """``docker service update --image``, waiting for it to converge or roll back."""
    return subprocess.run(
        [DOCKER, "service", "update", "--detach=false", "--no-resolve-image", "--image", image,
         LOCATOR],
        capture_output=True, text=True, timeout=600,
    )  # fmt: skip


def settled() -> dict[str, str] | None:
    """The locator's update status once its rollback has ended (or paused), else None."""
    status: dict[str, str] = service(LOCATOR)[0].get("UpdateStatus", {})
    ended = ("rollback_completed", "rollback_paused", "paused")
    return status if status.get("State") in ended else None


def loaded(key: str, frames: list[np.ndarray], sessions: int, wide: int = 0) -> Load:
    """A load over ``sessions`` new sessions of ``frames`` (ula-8's) and ``wide`` of ula-64,
    started."""
    load = Load(key, frames)
    for _ in range(sessions):
        load.join_session(new_session(key)[0])
    frames64 = route_frames(64)
    for _ in range(wide):
        load.join_session(new_session(key, 64)[0], frames64)
    load.start()
    return load


@pytest.mark.compose
def test_a_rolling_update_to_a_new_bundle_image_fails_no_frame(swarm: None) -> None:
    """ula-64's new version in a new image while sessions of ula-8 and of ula-64 send frames
    through nginx: no frame fails, each session keeps its version (a new replica serves the old
    ula-64 from /models/.previous), every replica then serves the new ula-64 to new sessions,
    and a reset naming the model moves an old ula-64 session onto it."""
    key, frames = api_keys()["fleet-a"], route_frames()
    (old,) = current_versions("ula-64")
    (ula8,) = current_versions("ula-8")
    wide, version = new_session(key, 64)
    frame64 = route_frames(64)[0]
    assert version == old and post_frame(frame64, 0.0, key, wide).status_code == 200
    load = loaded(key, frames, 4, wide=4)
    start = time.monotonic()
    try:
        time.sleep(2.0)
        done = update(IMAGES["new"])
        fresh = [new_session(key, 64) for _ in range(2)]
        for session, _ in fresh:
            load.join_session(session, route_frames(64))
        for _ in range(2):
            load.join_session(new_session(key)[0])
        time.sleep(3.0)
    finally:
        load.done.set()
        load.join(30)
    elapsed = time.monotonic() - start
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
    now = current_versions("ula-64")
    print(
        f"rolling update to {IMAGES['new']}: {load.sent} frames in {elapsed:.1f} s "
        f"({load.sent / elapsed:.0f}/s), {len(load.failed)} failed; ula-64 {old} -> {now}"
    )
    assert not load.failed, load.failed[:5]
    assert len(now) == 1 and now != {old}
    assert {t["Image"] for t in running_tasks()} == {IMAGES["new"]}
    assert {version for _, version in fresh} == now
    new_ids = {session for session, _ in fresh}
    for session, versions in load.sessions.items():
        kept = now if session in new_ids else {old} if session in load.routes else {ula8}
        assert set(versions) == kept and len(versions) > 3, (session, set(versions), kept)
    pinned = post_frame(frame64, FRAME_INTERVAL_S, key, wide)
    assert pinned.status_code == 200 and pinned.json()["model_version"] == old, pinned.text
    reset = httpx.post(
        f"{URL}/sessions/{wide}/reset",
        json={"model": "ula-64"},
        headers={"X-API-Key": key},
        timeout=10.0,
    )
    assert reset.status_code == 200 and {reset.json()["model_version"]} == now, reset.text
    moved = post_frame(frame64, 2 * FRAME_INTERVAL_S, key, wide)
    assert moved.status_code == 200 and {moved.json()["model_version"]} == now, moved.text


@pytest.mark.compose
def test_a_broken_bundle_image_is_rolled_back_with_no_failed_frame(swarm: None) -> None:
    """An image whose ula-64 fails its checks: its first new replica never gets ready, so its
    health check fails, the update rolls back on its own and the old replicas served every
    frame meanwhile; the service is back on its image and versions."""
    key, frames = api_keys()["fleet-a"], route_frames()
    (before,) = {t["Image"] for t in running_tasks()}
    versions = current_versions("ula-64")
    load = loaded(key, frames, 4)
    start = time.monotonic()
    try:
        time.sleep(2.0)
        done = update(IMAGES["broken"])
        state = eventually(settled, timeout_s=300, what="the update rolled back", interval_s=1.0)
        time.sleep(2.0)
    finally:
        load.done.set()
        load.join(30)
    elapsed = time.monotonic() - start
    print(
        f"update to {IMAGES['broken']}: {state['State']} ({state.get('Message')}) after "
        f"{elapsed:.0f} s; {load.sent} frames, {len(load.failed)} failed; "
        f"update's exit status {done.returncode}"
    )
    assert state["State"] == "rollback_completed", state
    assert not load.failed, load.failed[:5]
    spec = service(LOCATOR)[0]["Spec"]["TaskTemplate"]["ContainerSpec"]["Image"]
    assert spec == before
    wait_locators(before, timeout_s=60)
    assert current_versions("ula-64") == versions
    # The replica that was rolled back: its bundle refused, so never ready (not a crash).
    (broken, *_) = docker(
        "ps", "-aq", "--filter", f"label=com.docker.swarm.service.name={LOCATOR}",
        "--filter", f"ancestor={IMAGES['broken']}",
    ).split()  # fmt: skip
    health = json.loads(docker("inspect", "-f", "{{json .State.Health}}", broken))
    print(f"the broken replica's health: {health['Status']}")
    assert health["Status"] == "unhealthy"
    refused = [line for line in logs(broken) if "model loading failed" in line]
    assert refused and "ula-64" in refused[0], refused
