"""The committed ``openapi.yaml`` is the app's schema, and fuzzing it finds no server error."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import yaml

from service.cli import render_openapi
from tests.service.conftest import ROOT, Server

SCHEMA = ROOT / "openapi.yaml"


def test_committed_schema_matches_the_app() -> None:
    assert SCHEMA.read_text() == render_openapi(), "openapi.yaml drifted: run `hynn openapi`"


def test_schema_documents_every_route_and_body_format() -> None:
    schema = yaml.safe_load(SCHEMA.read_text())
    assert set(schema["paths"]) == {
        "/sessions",
        "/sessions/{session_id}",
        "/sessions/{session_id}/reset",
        "/sessions/{session_id}/odometry",
        "/locate",
        "/locate/batch",
        "/models",
        "/healthz",
        "/readyz",
        "/metrics",
    }
    body = schema["paths"]["/locate"]["post"]["requestBody"]["content"]
    assert set(body) == {"application/json", "application/msgpack", "application/octet-stream"}
    assert "LocateRequest" in schema["components"]["schemas"]
    assert "LocateBatchRequest" in schema["components"]["schemas"]


def test_check_command_detects_drift(tmp_path: Path) -> None:
    out = tmp_path / "openapi.yaml"
    cmd = [sys.executable, "-m", "service.cli", "openapi", "--out", str(out)]
    assert subprocess.run([*cmd, "--check"], capture_output=True).returncode == 1
    assert subprocess.run(cmd, capture_output=True).returncode == 0
    assert subprocess.run([*cmd, "--check"], capture_output=True).returncode == 0


def test_schemathesis_finds_no_server_error(server: Server) -> None:
    st = shutil.which("st", path=str(Path(sys.executable).parent))
    assert st is not None, "schemathesis (st) is part of the dev dependencies"
    run = subprocess.run(
        [st, "run", str(SCHEMA), "--url", server.url, "--checks", "not_a_server_error",
         "--max-examples", "25", "--workers", "1", "--seed", "1", "--no-color"],
        capture_output=True, text=True, timeout=240,
    )  # fmt: skip
    assert run.returncode == 0, run.stdout[-4000:] + run.stderr[-2000:]
    assert "passed" in run.stdout
