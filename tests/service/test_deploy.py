"""Deployment shapes: Redis shared by servers and workers, restarts, API keys, CLI refusals."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import httpx
import numpy as np
import pytest

from tests.conftest import NotInTime, eventually
from tests.service.conftest import ROOT, Redis, ServerFactory, serve_cli
from tests.service.frames import csi_json, frames_at, straight_route_mm

MODEL = "ula-16-knn"


@pytest.fixture(scope="module")
def one_bundle(models_dir: Path) -> Path:
    return models_dir / MODEL  # a bundle directory is also a valid --models


def _frames(n: int) -> list[dict[str, object]]:
    h = frames_at(straight_route_mm((-1300.0, 1400.0), (30.0, 20.0), n), 16, seed=2)
    return [{"timestamp": 0.1 * i, "csi": csi_json(f)} for i, f in enumerate(h)]


def test_two_servers_share_sessions_through_redis_and_survive_restart(
    server_factory: ServerFactory, redis_server: Redis, one_bundle: Path
) -> None:
    a = server_factory("--session-store", redis_server.url, models=one_bundle)
    b = server_factory("--session-store", redis_server.url, models=one_bundle)
    frames = _frames(6)
    with a.client() as ca, b.client() as cb:
        sid = ca.post("/sessions", json={"model": MODEL}).json()["session_id"]
        for i, f in enumerate(frames[:4]):
            c = ca if i % 2 else cb  # alternate servers frame by frame
            r = c.post("/locate", json={"session_id": sid, **f})
            assert r.status_code == 200, r.text
        stale = ca.post("/locate", json={"session_id": sid, **frames[1]})
        assert stale.status_code == 409  # b's frames are visible to a
        assert cb.get(f"/sessions/{sid}").json()["frames"] == 4
        state = cb.get(f"/sessions/{sid}").json()["state"]
    a.stop()
    b.stop()
    c2 = server_factory("--session-store", redis_server.url, models=one_bundle)
    with c2.client() as c:
        info = c.get(f"/sessions/{sid}").json()
        assert info["frames"] == 4 and info["state"] == state  # survived the restart
        assert c.post("/locate", json={"session_id": sid, **frames[4]}).status_code == 200


def _locate_pids(log: Path) -> list[int]:
    """The worker of every answered ``/locate``, from the server's JSON access log."""
    pids = []
    for line in log.read_text().splitlines():
        if not line.startswith("{"):
            continue
        entry = json.loads(line)
        if entry.get("msg") == "request" and entry.get("route") == "/locate":
            assert entry["status"] == 200, entry
            pids.append(int(entry["pid"]))
    return pids


def test_two_workers_share_one_redis(
    server_factory: ServerFactory, redis_server: Redis, one_bundle: Path
) -> None:
    s = server_factory(
        "--workers", "2", "--session-store", redis_server.url, "--access-log", models=one_bundle
    )
    streak = 0

    def ten_ready_in_a_row() -> bool:  # each worker loads its own models: fresh connections agree
        nonlocal streak
        streak = streak + 1 if httpx.get(f"{s.url}/readyz").status_code == 200 else 0
        return streak == 10

    try:
        eventually(ten_ready_in_a_row, timeout_s=15.0, what="both workers ready")
    except NotInTime as exc:
        pytest.fail(f"{exc}: {s.log.read_text()[-3000:]}")
    frames = _frames(40)
    sid = httpx.post(f"{s.url}/sessions", json={"model": MODEL}).json()["session_id"]
    sent = 0
    for f in frames:  # a new connection per frame: the kernel spreads them over the workers
        r = httpx.post(f"{s.url}/locate", json={"session_id": sid, **f}, timeout=30)
        assert r.status_code == 200, r.text
        sent += 1
        if sent >= 8 and len(set(_locate_pids(s.log))) == 2:
            break
    info = httpx.get(f"{s.url}/sessions/{sid}").json()
    assert info["frames"] == sent and info["last_timestamp"] == pytest.approx(0.1 * (sent - 1))

    def every_answer_logged() -> list[int] | None:  # logged just after the answer is sent
        pids = _locate_pids(s.log)
        return pids if len(pids) >= sent else None

    pids = eventually(every_answer_logged, timeout_s=5.0, what=f"{sent} answers in the log")
    assert len(pids) == sent and len(set(pids)) == 2, f"one worker served all {sent} frames"


def test_api_keys_guard_routes_and_sessions(
    server_factory: ServerFactory, one_bundle: Path
) -> None:
    s = server_factory(models=one_bundle, api_keys=["alpha", "beta"])
    with s.client() as c:
        assert c.get("/models").status_code == 401
        assert c.get("/models", headers={"X-API-Key": "wrong"}).status_code == 401
        assert c.get("/healthz").status_code == 200  # probes stay open
        r = c.post("/sessions", json={"model": MODEL}, headers={"X-API-Key": "alpha"})
        assert r.status_code == 201
        sid = r.json()["session_id"]
        h = frames_at(np.array([[-800.0, 1800.0]]), 16)[0]
        body = {"session_id": sid, "timestamp": 0.0, "csi": csi_json(h)}
        assert c.post("/locate", json=body, headers={"X-API-Key": "alpha"}).status_code == 200
        assert c.post("/locate", json=body).status_code == 401  # the DirectRoute checks keys too
        assert c.post("/locate/batch", json=body, headers={"X-API-Key": "no"}).status_code == 401
        other = c.post("/locate", json=body, headers={"X-API-Key": "beta"})
        assert other.status_code == 403 and "another API key" in other.json()["detail"]
        assert c.delete(f"/sessions/{sid}", headers={"X-API-Key": "beta"}).status_code == 403


def test_cli_refuses_bad_configurations(one_bundle: Path, tmp_path: Path) -> None:
    r = serve_cli("--models", str(one_bundle), "--workers", "2")
    assert r.returncode == 2 and "redis://" in r.stderr
    r = serve_cli("--models", str(tmp_path / "missing"))
    assert r.returncode == 2 and "does not exist" in r.stderr
    r = serve_cli("--models", str(one_bundle), "--port", "70000")
    assert r.returncode == 2 and "port" in r.stderr
    r = serve_cli("--models", str(one_bundle), "--max-batch", "0")
    assert r.returncode == 2 and "max_batch" in r.stderr
    r = serve_cli("--models", str(one_bundle), env={"HYNN_MAX_WAIT_MS": "-1"})  # env is read too
    assert r.returncode == 2 and "max_wait_ms" in r.stderr


def test_broken_bundle_keeps_service_alive_but_not_ready(
    server_factory: ServerFactory, tmp_path: Path, one_bundle: Path
) -> None:
    broken = tmp_path / "broken"
    shutil.copytree(one_bundle, broken)
    (broken / "model.onnx").write_bytes(b"not a model")
    s = server_factory(models=broken, probe="/healthz")

    def refused_for_its_digest() -> httpx.Response | None:
        r = httpx.get(f"{s.url}/readyz")
        return r if "sha256" in r.text else None

    r = eventually(
        refused_for_its_digest, timeout_s=10.0, what="/readyz naming the sha256", interval_s=0.1
    )
    assert r.status_code == 503 and "sha256 does not match" in r.json()["detail"]
    h = frames_at(np.array([[-800.0, 1800.0]]), 16)[0]
    r = httpx.post(f"{s.url}/locate", json={"csi": csi_json(h)})
    assert r.status_code == 503 and "BundleError" in r.json()["detail"]


def test_service_never_imports_torch_or_model_export() -> None:
    code = (
        "import sys, service.app, service.cli; "
        "service.app.create_app(); "
        "bad = [m for m in ('torch', 'model_export') if m in sys.modules]; "
        "print(bad); sys.exit(1 if bad else 0)"
    )
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr
