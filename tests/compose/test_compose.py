"""The docker-compose topology, run for real, and its fault drills (``make compose-test``).

Deselected from ``make test`` (marker ``compose``): ``docker/compose-test.sh`` builds the images,
makes base-image stand-ins where Docker Hub cannot be reached, writes the secrets (API keys, Redis
passwords) into ``HYNN_SECRETS_DIR`` and runs this module. The host talks to the proxy's loopback
port only, with the API keys of two fleets; what is not public (``/metrics``, Redis's admin user)
is reached from inside the containers. Every drill leaves two healthy replicas behind it.
"""

from __future__ import annotations

import json
import os
import subprocess
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest

from simulator_client.client import KalmanSpec, LocateClient
from tests.compose.drills import (
    FRAME_INTERVAL_S,
    ROOT,
    SESSION,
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

pytestmark = pytest.mark.compose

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
RESULTS = ROOT / "results" / "compose-test"
#: Run inside a locator container: its own /metrics (nginx answers 404 for it).
SCRAPE = (
    "import urllib.request as u; "
    "print(u.urlopen('http://127.0.0.1:8000/metrics', timeout=5).read().decode())"
)


#: Run inside a locator container: METHOD ROUTE SECRET, a request to that replica itself with the
#: first key of /run/secrets/SECRET (read there: no key on a command line); prints the status,
#: then the body.
ON_REPLICA = """
import sys, urllib.request as u
method, route, secret = sys.argv[1:4]
key = open("/run/secrets/" + secret).read().split()[0].split(":", 1)[-1]
request = u.Request("http://127.0.0.1:8000" + route, method=method, headers={"X-API-Key": key})
try:
    answer = u.urlopen(request, timeout=120)
except u.HTTPError as refused:
    answer = refused
print(answer.status)
print(answer.read().decode())
"""
#: Run in the trainer's image with the models volume: MODELS NAME VERSION, a new version of a
#: bundle (its manifest declaring ``version``), written aside in a hidden folder, then swapped in.
NEW_VERSION = """
import dataclasses, os, shutil, sys
from csi.bundle import BundleManifest
models, name, version = sys.argv[1:4]
live, new, old = (os.path.join(models, p) for p in (name, f".{name}.new", f".{name}.old"))
shutil.rmtree(new, ignore_errors=True)
shutil.copytree(live, new)
dataclasses.replace(BundleManifest.load(new), version=version).write(new)
os.rename(live, old)
os.rename(new, live)
shutil.rmtree(old)
"""
#: Run inside a locator container: a GET of Prometheus's HTTP API (it has no host port).
PROMETHEUS_API = (
    "import sys, urllib.request as u; "
    "print(u.urlopen('http://prometheus:9090/api/v1/' + sys.argv[1], timeout=5).read().decode())"
)


def compose(*args: str, timeout: float = 600.0) -> str:
    done = subprocess.run(
        [*COMPOSE, *args], cwd=ROOT, capture_output=True, text=True, timeout=timeout
    )
    if done.returncode != 0:
        raise AssertionError(f"docker-compose {' '.join(args)} failed:\n{done.stderr[-3000:]}")
    return done.stdout


def redis_admin(*args: str) -> str:
    """A redis-cli command as Redis's ``admin`` user, inside the redis container (the password
    read there from its secret: it is on no command line)."""
    script = (
        'REDISCLI_AUTH="$(cat /run/secrets/redis_admin_password)" exec redis-cli --user admin "$@"'
    )
    return compose("exec", "-T", "redis", "sh", "-c", script, "redis-admin", *args).strip()


def locators() -> list[str]:
    """Ids of the running locator containers."""
    return compose("ps", "-q", "locator").split()


def address(container: str) -> str:
    return docker(
        "inspect", "-f", "{{range .NetworkSettings.Networks}}{{.IPAddress}}{{end}}", container
    ).strip()


def wait_healthy(n: int, timeout_s: float = 180.0) -> list[str]:
    """The ids of the ``n`` locators once every one is healthy (the last states on a failure)."""

    def healthy() -> list[str]:
        ids = locators()
        states = [docker("inspect", "-f", "{{.State.Health.Status}}", c).strip() for c in ids]
        if len(ids) != n or any(s != "healthy" for s in states):
            raise AssertionError(f"have {list(zip(ids, states, strict=True))}")
        return ids

    return eventually(
        healthy,
        timeout_s=timeout_s,
        what=f"{n} healthy locators",
        interval_s=1.0,
        ignoring=(AssertionError,),
    )


@pytest.fixture(scope="module")
def topology() -> Iterator[None]:
    require_environment("HYNN_PYTHON_IMAGE", "HYNN_REDIS_IMAGE")
    RESULTS.mkdir(parents=True, exist_ok=True)
    os.chown(RESULTS, 10001, 10001)  # the images run as uid 10001
    compose("down", "-v", "--remove-orphans")
    try:
        start = time.monotonic()
        compose("up", "-d", "--no-build", "proxy", "prometheus", timeout=1200)
        wait_healthy(2)
        with LocateClient(URL, api_key=api_keys()["fleet-a"]) as client:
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
    return route_frames()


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


def prometheus_api(path: str) -> Any:
    """The ``data`` of a Prometheus API answer, asked from inside the network."""
    answer = json.loads(docker("exec", locators()[0], "python", "-c", PROMETHEUS_API, path))
    assert answer["status"] == "success", answer
    return answer["data"]


def test_prometheus_scrapes_both_replicas_and_records_per_model_figures(
    topology: None, frames: list[np.ndarray]
) -> None:
    """Its targets API shows both replicas up (found in Docker's DNS), and after a tuned
    session's frames the per-model recording rules have values."""
    start = time.monotonic()
    replicas = {f"{address(c)}:8000" for c in wait_healthy(2)}

    def replicas_up() -> set[str]:
        targets = prometheus_api("targets?state=active")["activeTargets"]
        up = {
            t["labels"]["instance"]
            for t in targets
            if t["labels"]["job"] == "hynn-locator" and t["health"] == "up"
        }
        return up if up == replicas else set()

    up = eventually(replicas_up, timeout_s=90, what="both replicas up in Prometheus", interval_s=2)
    print(f"Prometheus: {sorted(up)} up after {time.monotonic() - start:.0f} s")
    with LocateClient(URL, api_key=api_keys()["fleet-b"]) as client:
        session = client.create_session(8, KalmanSpec.named("tuned"))
        # In two parts, two scrapes apart: a series' first sample is where its rate starts (a
        # fresh topology's first frames make the series), so growth must come after it.
        stream(client, session, frames[:20])
        time.sleep(9.0)
        stream(client, session, frames[20:], t0=20 * FRAME_INTERVAL_S)

    def recorded(rule: str) -> dict[str, float]:
        result = prometheus_api(f"query?query={rule}")["result"]
        return {r["metric"]["model"]: float(r["value"][1]) for r in result}

    def per_model() -> dict[str, dict[str, float]] | None:
        figures = {
            rule: recorded(rule)
            for rule in ("model:hynn_frames:rate1m", "model:hynn_fix_nis:mean5m")
        }
        # The 8-antenna model, whichever version serves it.
        ula8 = [[x for m, x in v.items() if m.split("@")[0] == "ula-8"] for v in figures.values()]
        return figures if all(x and min(x) > 0 for x in ula8) else None

    figures = eventually(per_model, timeout_s=90, what="per-model recording rules", interval_s=2)
    p99 = recorded("model:hynn_locate_latency_seconds:p99_5m")
    alerts = [(a["labels"]["alertname"], a["state"]) for a in prometheus_api("alerts")["alerts"]]
    print(f"recorded after {time.monotonic() - start:.0f} s: {figures}, p99 {p99}; alerts {alerts}")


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
    with LocateClient(URL, api_key=api_keys()["fleet-a"]) as client:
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
    docker("rm", "-f", victim)  # killed by hand: its restart policy leaves it stopped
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
    with LocateClient(URL, api_key=api_keys()["fleet-a"]) as client:
        session = client.create_session(8, KalmanSpec.named("tuned"))
        stream(client, session, frames[:30])
    served = [line for line in logs(newcomer)[logs_before:] if "/locate" in line]
    assert served, "the new replica served no frame"


def test_a_redis_restart_costs_no_session(topology: None, frames: list[np.ndarray]) -> None:
    with LocateClient(URL, api_key=api_keys()["fleet-a"]) as client:
        session = client.create_session(8, KalmanSpec.named("tuned"))
        stream(client, session, frames[:20])
        compose("stop", "redis")
        away = post_frame(frames[20], 20 * FRAME_INTERVAL_S, api_keys()["fleet-a"], session)
        assert away.status_code == 503, away.text
        assert float(away.headers["Retry-After"]) > 0
        # Still ready (stateless /locate needs no store), and saying which part is not.
        ready = httpx.get(f"{URL}/readyz", timeout=10.0)
        assert ready.status_code == 200 and ready.json()["session_store"] == "unavailable"
        back = threading.Timer(3.0, lambda: compose("start", "redis"))
        back.start()
        trips = stream(client, session, frames[20:], t0=20 * FRAME_INTERVAL_S)
        back.join()
        info = client.session(session)
    print(f"redis away ~3 s: the waiting frame took {trips[0]:.1f} s")
    assert info["frames"] == len(frames)
    assert info["accepted"] + info["rejected"] == len(frames)


def test_operator_routes_are_not_public_and_keys_are_required(topology: None) -> None:
    for route in ("/metrics", "/docs", "/redoc", "/openapi.json", "/admin/models/reload"):
        public = httpx.get(f"{URL}{route}", timeout=10.0)
        assert public.status_code == 404, (route, public.status_code)
    reload = httpx.post(f"{URL}/admin/models/reload", timeout=10.0)
    assert reload.status_code == 404, reload.text  # not proxied: reload on each replica itself
    # From inside the network the exposition is there.
    scraped = docker("exec", locators()[0], "python", "-c", SCRAPE)
    assert "# TYPE hynn_" in scraped
    keyless = httpx.post(f"{URL}/sessions", json=SESSION, timeout=10.0)
    assert keyless.status_code == 401, keyless.text
    wrong = httpx.get(f"{URL}/models", headers={"X-API-Key": "not-a-key"}, timeout=10.0)
    assert wrong.status_code == 401, wrong.text


def test_docker_inspect_shows_no_secret(topology: None) -> None:
    """Commands, entrypoints, environment and health checks of every container: no password
    or API key (each is a file under /run/secrets)."""
    secrets = Path(os.environ["HYNN_SECRETS_DIR"])
    values = [v.split(":", 1)[-1] for v in (secrets / "hynn_api_keys").read_text().split()]
    values += [
        (secrets / n).read_text().strip() for n in ("redis_password", "redis_admin_password")
    ]
    containers = compose("ps", "-q").split()
    assert len(containers) >= 4  # redis, two locators, the proxy
    inspected = docker("inspect", *containers)
    assert "/run/secrets/" in inspected
    for value in values:
        assert value not in inspected


def test_a_replica_whose_process_exits_is_restarted_by_its_policy(
    topology: None, frames: list[np.ndarray]
) -> None:
    """``restart: unless-stopped``: a server that exits (not stopped by hand) comes back in the
    same container, and frames meanwhile go to the other replica."""
    victim = locators()[0]
    before = int(docker("inspect", "-f", "{{.RestartCount}}", victim))
    with LocateClient(URL, api_key=api_keys()["fleet-a"]) as client:
        session = client.create_session(8, KalmanSpec.named("tuned"))
        exit_now = lambda: docker("exec", victim, "sh", "-c", "kill -TERM 1")  # noqa: E731
        stream(client, session, frames[:30], during=(10, exit_now))
        assert client.session(session)["frames"] == 30
    eventually(
        lambda: int(docker("inspect", "-f", "{{.RestartCount}}", victim)) != before,
        timeout_s=60,
        what="the replica restarted",
        interval_s=0.5,
    )
    assert victim in wait_healthy(2)  # the same container, healthy again


def test_a_full_redis_refuses_session_writes_and_keeps_every_session(
    topology: None, frames: list[np.ndarray]
) -> None:
    """Redis at its memory limit (noeviction): session requests answer 503 with Retry-After,
    the stateless /locate still answers, and once there is room again both fleets' sessions go
    on where they were: none was dropped to make room, no refused frame was counted."""
    keys = api_keys()
    with (
        LocateClient(URL, api_key=keys["fleet-a"]) as fleet_a,
        LocateClient(URL, api_key=keys["fleet-b"]) as fleet_b,
    ):
        session_a = fleet_a.create_session(8, KalmanSpec.named("tuned"))
        session_b = fleet_b.create_session(8, KalmanSpec.named("tuned"))
        stream(fleet_a, session_a, frames[:10])
        stream(fleet_b, session_b, frames[:10])
        limit = redis_admin("CONFIG", "GET", "maxmemory").split()[-1]
        # Below what it holds already: every write that could grow it is refused (OOM).
        assert redis_admin("CONFIG", "SET", "maxmemory", "1") == "OK"
        try:
            refused_frame = post_frame(
                frames[10], 10 * FRAME_INTERVAL_S, keys["fleet-a"], session_a
            )
            refused_create = httpx.post(
                f"{URL}/sessions",
                json=SESSION,
                headers={"X-API-Key": keys["fleet-b"]},
                timeout=10.0,
            )
            stateless = post_frame(frames[10], 0.0, keys["fleet-a"])
            ready = httpx.get(f"{URL}/readyz", timeout=10.0)
        finally:
            assert redis_admin("CONFIG", "SET", "maxmemory", limit) == "OK"
        for refused in (refused_frame, refused_create):
            assert refused.status_code == 503, refused.text
            assert float(refused.headers["Retry-After"]) > 0
            assert "memory" in refused.json()["detail"]  # full, not refused for another reason
        assert stateless.status_code == 200, stateless.text
        assert ready.status_code == 200, ready.text
        print(f"store full: frame 503 '{refused_frame.json()['detail']}'")
        # Room again: the refused frame is sent again and counted once; both sessions go on.
        stream(fleet_a, session_a, frames[10:20], t0=10 * FRAME_INTERVAL_S)
        assert fleet_b.session(session_b)["frames"] == 10  # fleet b's session untouched
        stream(fleet_b, session_b, frames[10:20], t0=10 * FRAME_INTERVAL_S)
        info_a, info_b = fleet_a.session(session_a), fleet_b.session(session_b)
        assert fleet_b.create_session(8, KalmanSpec.named("tuned"))
    assert info_a["frames"] == info_b["frames"] == 20
    assert info_a["accepted"] + info_a["rejected"] == 20


def on_replica(container: str, method: str, route: str, secret: str) -> tuple[int, Any]:
    """A request to one replica itself, from inside its container (not through nginx)."""
    out = docker("exec", container, "python", "-c", ON_REPLICA, method, route, secret)
    status, body = out.split("\n", 1)
    return int(status), json.loads(body)


#: Requests per replica in the drill's reload and its check: each is a new connection, which one
#: of the replica's uvicorn workers accepts (each worker has its own registry).
PER_WORKER_TRIES = 6


def current_versions(model: str) -> dict[str, set[str]]:
    """Replica -> the versions ``model`` names there (``GET /models``, several times: every
    worker should answer one of them)."""
    found: dict[str, set[str]] = {}
    for c in locators():
        for _ in range(PER_WORKER_TRIES):
            status, listed = on_replica(c, "GET", "/models", "hynn_api_keys")
            assert status == 200, listed
            (version,) = [m["version"] for m in listed if m["model_id"] == model and m["current"]]
            found.setdefault(c, set()).add(version)
    return found


def reload_replica(container: str) -> list[str]:
    """``POST /admin/models/reload`` on one replica, once per try (see PER_WORKER_TRIES);
    the outcomes of the model bundles' answers, in order."""
    outcomes = []
    for _ in range(PER_WORKER_TRIES):
        status, answer = on_replica(container, "POST", "/admin/models/reload", "hynn_admin_keys")
        assert status == 200, answer
        outcomes.append(",".join(sorted({b["outcome"] for b in answer["bundles"]})))
    return outcomes


def test_a_rolling_upgrade_under_load_fails_no_frame(
    topology: None, frames: list[np.ndarray]
) -> None:
    """A new version of ula-8 put into the models volume while frames flow through nginx, then
    each replica reloaded in turn: between the reloads, sessions made on the upgraded replica
    are served by the other (it loads their version on the miss); at the end every replica
    serves the new version, the sessions from before kept theirs, the new ones have the new."""
    key, model = api_keys()["fleet-a"], "ula-8"
    replicas = wait_healthy(2)
    logs_before = {c: len(logs(c)) for c in replicas}
    (old,) = set.union(*current_versions(model).values())
    new = f"drill-{int(time.time())}"
    load = Load(key, frames)
    before = [new_session(key) for _ in range(4)]
    assert {v for _, v in before} == {old}
    for session, _ in before:
        load.join_session(session)
    start = time.monotonic()
    load.start()
    try:
        time.sleep(2.0)
        # The locators mount the models read-only: the trainer's image writes the new version.
        script = ["python", "-c", NEW_VERSION, "/models", model, new]
        compose("run", "--rm", "--no-deps", "-T", "trainer", *script)
        between: list[tuple[str, str]] = []
        reloads = []
        for i, replica in enumerate(replicas):
            reloads.append(reload_replica(replica))
            if i == 0:  # one replica has it, the other not yet
                between = [new_session(key) for _ in range(10)]
                for session, _ in between:
                    load.join_session(session)
                time.sleep(3.0)
        after = [new_session(key) for _ in range(2)]
        for session, _ in after:
            load.join_session(session)
        time.sleep(4.0)
    finally:
        load.done.set()
        load.join(30)
    elapsed = time.monotonic() - start
    versions = current_versions(model)
    mid = {v for _, v in between}
    misses = sum(
        "loaded on a request" in line for c in replicas for line in logs(c)[logs_before[c] :]
    )
    print(
        f"rolling upgrade {old} -> {new}: {load.sent} frames in {elapsed:.1f} s "
        f"({load.sent / elapsed:.0f}/s), "
        f"{len(load.failed)} failed; sessions made between the reloads: {len(between)} "
        f"({sum(v == new for _, v in between)} on the new version); loads on a miss: {misses}; "
        f"replicas now {versions}; reloads {reloads}"
    )
    assert not load.failed, load.failed[:5]
    assert versions == {c: {new} for c in replicas}
    for sessions, version in ((before, old), (after, new)):
        for session, made in sessions:
            assert made == version and set(load.sessions[session]) == {version}, session
            assert len(load.sessions[session]) > 3, session
    for session, made in between:
        assert set(load.sessions[session]) == {made}, session
    assert mid == {old, new}  # sessions of both versions ran while the replicas disagreed
    assert misses > 0  # and the replica behind served the new sessions' version
    # nginx keeps /admin inside the network.
    public = httpx.post(f"{URL}/admin/models/reload", headers={"X-API-Key": key}, timeout=10.0)
    assert public.status_code == 404, public.text
