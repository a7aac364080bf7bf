"""Static checks of docker/: no Docker engine runs here, so the files are checked, not run.

Every command in the compose file must parse with the real `hynn` CLI, every HYNN_* variable
must be a setting of the service, every referenced file and Dockerfile target must exist, and
the ports must agree between the service, the replicas and the proxy.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from hynn.cli import build_parser
from service.settings import Settings

ROOT = Path(__file__).resolve().parents[1]
DOCKER = ROOT / "docker"
COMPOSE = yaml.safe_load((DOCKER / "docker-compose.yml").read_text())
DOCKERFILE = (DOCKER / "Dockerfile").read_text()
SERVICES = COMPOSE["services"]


def _require_tool(name: str) -> str:
    path = shutil.which(name) or shutil.which(name, path=str(Path(sys.executable).parent))
    if path is None:
        if os.environ.get("CI"):
            pytest.fail(f"{name} is required in CI (.ci/run installs it)")
        pytest.skip(f"{name} is not installed here")
    return path


def test_dockerfile_targets_and_copies_exist():
    targets = set(re.findall(r"^FROM \S+ AS (\S+)$", DOCKERFILE, re.MULTILINE))
    assert {"train", "runtime"} <= targets
    for source in re.findall(r"^COPY (\S+) ", DOCKERFILE, re.MULTILINE):
        assert (ROOT / source).exists(), source
    runtime = DOCKERFILE.split("AS runtime", 1)[1]
    assert "USER 10001" in runtime and "HEALTHCHECK" in runtime and "/readyz" in runtime
    assert "[serve]" in runtime and "[train" not in runtime  # no PyTorch in the serving image


def test_compose_builds_point_at_real_targets():
    for name, service in SERVICES.items():
        build = service.get("build")
        if build is None:
            continue
        context = (DOCKER / build["context"]).resolve()
        assert context == ROOT, name
        assert (context / build["dockerfile"]).is_file(), name
        assert f"AS {build['target']}" in DOCKERFILE, name


def test_every_hynn_command_parses_with_the_real_cli():
    parser = build_parser()
    commands = {n: s["command"] for n, s in SERVICES.items() if s.get("command", [""])[0] == "hynn"}
    assert set(commands) == {"trainer", "locator", "simulator"}
    for name, command in commands.items():
        args = parser.parse_args(command[1:])
        assert callable(args.func), name


def test_environment_variables_are_service_settings():
    fields = {f"HYNN_{f.upper()}" for f in Settings.model_fields}
    for name, service in SERVICES.items():
        for variable in service.get("environment", {}):
            assert variable in fields, (name, variable)
    Settings(**{k[5:].lower(): v for k, v in SERVICES["locator"]["environment"].items()})


def test_ports_sessions_and_volumes_agree():
    locator = SERVICES["locator"]
    command = locator["command"]
    port = command[command.index("--port") + 1]
    assert locator["expose"] == [port]
    assert locator["deploy"]["replicas"] >= 2
    store = command[command.index("--session-store") + 1]
    assert store.startswith("redis://redis:") and "redis" in SERVICES
    assert int(command[command.index("--workers") + 1]) > 1  # workers share Redis sessions
    nginx = (DOCKER / "nginx.conf").read_text()
    assert f"server locator:{port};" in nginx
    listen = re.search(r"listen (\d+);", nginx).group(1)
    assert SERVICES["proxy"]["ports"] == [f"127.0.0.1:{listen}:{listen}"]
    simulate = SERVICES["simulator"]["command"]
    assert simulate[simulate.index("--url") + 1] == f"http://proxy:{listen}"
    declared = set(COMPOSE["volumes"])
    for name, service in SERVICES.items():
        for volume in service.get("volumes", []):
            source = volume.split(":")[0]
            if source.startswith("."):
                assert source == "../results" or (DOCKER / source).exists(), (name, volume)
            else:
                assert source in declared, (name, volume)
    trainer = SERVICES["trainer"]["command"]
    locator_models = command[command.index("--models") + 1]
    assert trainer[trainer.index("--models") + 1] == locator_models


def test_docker_compose_validates_the_file():
    tool = _require_tool("docker-compose")
    result = subprocess.run(
        [tool, "-f", str(DOCKER / "docker-compose.yml"), "config", "-q"],
        capture_output=True,
        text=True,
    )
    assert result.returncode == 0, result.stderr


def test_hadolint_passes_the_dockerfile():
    tool = _require_tool("hadolint")
    result = subprocess.run([tool, str(DOCKER / "Dockerfile")], capture_output=True, text=True)
    assert result.returncode == 0, result.stdout + result.stderr
