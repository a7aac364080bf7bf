"""Static checks of docker/, in every test run (``tests/compose`` runs the topology for real).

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
TEST_OVERRIDE = yaml.safe_load((DOCKER / "compose.test.yml").read_text())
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
    runtime = DOCKERFILE.split("AS runtime", 1)[1].split("\nFROM ", 1)[0]
    assert "USER 10001" in runtime and "HEALTHCHECK" in runtime and "/readyz" in runtime
    assert "[serve]" in runtime and "[train" not in runtime  # no PyTorch in the serving image
    assert not DOCKERFILE.startswith("# syntax=")  # a frontend image would come from Docker Hub
    assert "ARG BASE_IMAGE=python:3.11-slim-bookworm" in DOCKERFILE  # users' default unchanged


def test_compose_builds_point_at_real_targets():
    for name, service in SERVICES.items():
        build = service.get("build")
        if build is None:
            continue
        context = (DOCKER / build["context"]).resolve()
        assert context == ROOT, name
        assert (context / build["dockerfile"]).is_file(), name
        assert f"AS {build['target']}" in DOCKERFILE, name


@pytest.mark.parametrize("services", [SERVICES, TEST_OVERRIDE["services"]], ids=["main", "test"])
def test_every_hynn_command_parses_with_the_real_cli(services):
    parser = build_parser()
    commands = {n: s["command"] for n, s in services.items() if s.get("command", [""])[0] == "hynn"}
    assert {"trainer", "simulator"} <= set(commands)
    for name, command in commands.items():
        args = parser.parse_args(command[1:])
        assert callable(args.func), name


def test_environment_variables_are_service_settings():
    fields = {f"HYNN_{f.upper()}" for f in Settings.model_fields}
    for services in (SERVICES, TEST_OVERRIDE["services"]):
        for name in ("locator", "simulator", "trainer"):
            for variable in services.get(name, {}).get("environment", {}):
                assert variable in fields, (name, variable)
    Settings(**{k[5:].lower(): v for k, v in SERVICES["locator"]["environment"].items()})


def test_ports_sessions_and_volumes_agree():
    locator = SERVICES["locator"]
    command = locator["command"]
    port = command[command.index("--port") + 1]
    assert locator["expose"] == [port]
    assert locator["deploy"]["replicas"] >= 2
    store = locator["environment"]["HYNN_SESSION_STORE"]
    assert store.startswith("redis://:${HYNN_REDIS_PASSWORD") and "@redis:6379/" in store
    assert int(command[command.index("--workers") + 1]) > 1  # workers share Redis sessions
    nginx = (DOCKER / "nginx.conf").read_text()
    assert f"set $locator http://locator:{port};" in nginx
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


def test_redis_is_locked_down():
    redis = SERVICES["redis"]
    command = redis["command"]
    assert command[command.index("--requirepass") + 1].startswith("${HYNN_REDIS_PASSWORD:?")
    assert command[command.index("--protected-mode") + 1] == "yes"
    assert command[command.index("--appendonly") + 1] == "yes"  # sessions survive a restart
    assert "ports" not in redis  # reached by the locators only, never from the host
    assert [v.split(":")[1] for v in redis["volumes"]] == [command[command.index("--dir") + 1]]


def test_the_proxy_retries_elsewhere_and_follows_new_replicas():
    nginx = (DOCKER / "nginx.conf").read_text()
    assert re.search(r"proxy_next_upstream [^;]*\berror\b[^;]*\bnon_idempotent\b", nginx)
    assert re.search(r"proxy_connect_timeout 1s;", nginx)
    # The name is resolved at run time (a variable in proxy_pass), every few seconds.
    assert re.search(r"resolver 127\.0\.0\.11 valid=\d+s", nginx)
    assert "set $locator http://locator:" in nginx and "proxy_pass $locator;" in nginx


def test_docker_compose_validates_the_files():
    tool = _require_tool("docker-compose")
    files = ["-f", str(DOCKER / "docker-compose.yml"), "-f", str(DOCKER / "compose.test.yml")]
    env = {k: v for k, v in os.environ.items() if k != "HYNN_REDIS_PASSWORD"}
    refused = subprocess.run(
        [tool, *files, "config", "-q"], capture_output=True, text=True, env=env
    )
    assert refused.returncode != 0 and "HYNN_REDIS_PASSWORD" in refused.stderr  # no default
    env["HYNN_REDIS_PASSWORD"] = "not-a-real-one"
    result = subprocess.run([tool, *files, "config", "-q"], capture_output=True, text=True, env=env)
    assert result.returncode == 0, result.stderr


def test_hadolint_passes_the_dockerfile():
    tool = _require_tool("hadolint")
    result = subprocess.run([tool, str(DOCKER / "Dockerfile")], capture_output=True, text=True)
    assert result.returncode == 0, result.stdout + result.stderr


def test_the_proxy_passes_websocket_upgrades_for_stream():
    nginx = (DOCKER / "nginx.conf").read_text()
    block = re.search(r"location = /stream \{(.*?)\}", nginx, re.S)
    assert block is not None
    assert "proxy_set_header Upgrade $http_upgrade;" in block.group(1)
    assert 'proxy_set_header Connection "upgrade";' in block.group(1)
    assert "proxy_http_version 1.1;" in block.group(1)
