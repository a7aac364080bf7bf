"""The committed ``openapi.yaml`` is the app's schema, and the server does what it says."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from service.cli import render_openapi
from tests.service.conftest import ROOT, Server, ServerFactory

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
        "/ui",
        "/live",
        "/admin/models/reload",
    }
    body = schema["paths"]["/locate"]["post"]["requestBody"]["content"]
    assert set(body) == {"application/json", "application/msgpack", "application/octet-stream"}
    assert "LocateRequest" in schema["components"]["schemas"]
    # a key is needed only by a server started with keys, and the scheme says so
    assert schema["paths"]["/locate"]["post"]["security"] == [{}, {"APIKeyHeader": []}]
    assert "API keys" in schema["components"]["securitySchemes"]["APIKeyHeader"]["description"]
    assert "LocateBatchRequest" in schema["components"]["schemas"]


@pytest.mark.slow  # starts a process: the openapi command, three times
def test_check_command_detects_drift(tmp_path: Path) -> None:
    out = tmp_path / "openapi.yaml"
    cmd = [sys.executable, "-m", "service.cli", "openapi", "--out", str(out)]
    assert subprocess.run([*cmd, "--check"], capture_output=True).returncode == 1
    assert subprocess.run(cmd, capture_output=True).returncode == 0
    assert subprocess.run([*cmd, "--check"], capture_output=True).returncode == 0


def _schemathesis(url: str, *headers: str) -> None:
    st = shutil.which("st", path=str(Path(sys.executable).parent))
    assert st is not None, "schemathesis (st) is part of the dev dependencies"
    config = Path(__file__).with_name("schemathesis.toml")
    run = subprocess.run(
        [st, "--config-file", str(config), "run", str(SCHEMA), "--url", url, "--checks", "all",
         "--max-examples", "20", "--workers", "1", "--seed", "1", "--no-color", *headers],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert run.returncode == 0, run.stdout[-6000:] + run.stderr[-2000:]
    assert " passed" in run.stdout and "failure" not in run.stdout


def test_schemathesis_all_checks_pass_without_api_keys(server: Server) -> None:
    _schemathesis(server.url)


def test_schemathesis_all_checks_pass_with_api_keys(server_factory: ServerFactory) -> None:
    keyed = server_factory(api_keys=["alpha"])
    _schemathesis(keyed.url, "-H", "X-API-Key: alpha")
    with keyed.client() as c:  # ...and without the key every route but the probes says 401
        assert c.get("/models").status_code == 401 and c.get("/healthz").status_code == 200
