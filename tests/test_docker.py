"""Static checks of docker/, in every test run (``tests/compose`` runs the topology for real).

Every command in the compose file must parse with the real `hynn` CLI, every HYNN_* variable
must be a setting of the service, every referenced file and Dockerfile target must exist, and
the ports must agree between the service, the replicas and the proxy. The hardening is checked
too: API keys on, every secret a file (none in a command, URL or environment variable), every
container unprivileged on a read-only root within limits, Redis's ACL and memory policy, and the
proxy's limits, hidden routes and safe retries.
"""

from __future__ import annotations

import os
import re
import shutil
import socket
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import yaml

from hynn.cli import build_parser
from service.settings import Settings
from tests.conftest import eventually, need

ROOT = Path(__file__).resolve().parents[1]
DOCKER = ROOT / "docker"
COMPOSE = yaml.safe_load((DOCKER / "docker-compose.yml").read_text())
TEST_OVERRIDE = yaml.safe_load((DOCKER / "compose.test.yml").read_text())
DOCKERFILE = (DOCKER / "Dockerfile").read_text()
SERVICES = COMPOSE["services"]
NGINX = re.sub(r"(?m)(^|\s)#.*$", "", (DOCKER / "nginx.conf").read_text())  # no comments
REDIS_ENTRYPOINT = DOCKER / "redis-entrypoint.sh"
COMPOSE_TEST = (DOCKER / "compose-test.sh").read_text()
LONG_RUNNING = ("redis", "locator", "proxy", "prometheus")
ONE_SHOT = ("trainer", "simulator")
SECRETS = (
    "hynn_api_keys",
    "hynn_admin_keys",
    "simulator_api_key",
    "redis_password",
    "redis_admin_password",
)


def _require_tool(name: str) -> str:
    path = shutil.which(name) or shutil.which(name, path=str(Path(sys.executable).parent))
    need(path is not None, f"{name} (.ci/run installs it)")
    assert path is not None
    return path


def test_dockerfile_targets_and_copies_exist():
    targets = set(re.findall(r"^FROM \S+ AS (\S+)$", DOCKERFILE, re.MULTILINE))
    assert {"train", "runtime"} <= targets
    # the build context is what .dockerignore lets through: '*' and then '!path' lines
    allowed = {
        line[1:].rstrip("/")
        for line in (ROOT / ".dockerignore").read_text().splitlines()
        if line.startswith("!")
    }
    for source in re.findall(r"^COPY (\S+) ", DOCKERFILE, re.MULTILINE):
        assert (ROOT / source).exists(), source
        assert source.rstrip("/") in allowed, f"{source} is copied but .dockerignore leaves it out"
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
    assert store == "redis://hynn@redis:6379/0"  # the ACL user; its password from a file
    assert int(command[command.index("--workers") + 1]) > 1  # workers share Redis sessions
    assert f"set $locator http://locator:{port};" in NGINX
    listen = _directives(NGINX, "listen")[0]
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


def _nginx_blocks(text: str, name: str) -> dict[str, str]:
    """``name ARGS { BODY }`` blocks of an nginx configuration -> {ARGS: BODY} (nested blocks
    inside BODY; quoted strings may hold braces)."""
    blocks, i = {}, 0
    for match in re.finditer(rf"(?m)^\s*{name}\s+([^{{;]*?)\s*\{{", text):
        if match.start() < i:
            continue
        depth, j, quote = 1, match.end(), ""
        while depth:
            c = text[j]
            if quote:
                quote = "" if c == quote and text[j - 1] != "\\" else quote
            elif c in "'\"":
                quote = c
            elif c == "{":
                depth += 1
            elif c == "}":
                depth -= 1
            j += 1
        blocks[match.group(1)] = text[match.end() : j - 1]
        i = j
    return blocks


SERVER = next(iter(_nginx_blocks(NGINX, "server").values()))
LOCATIONS = _nginx_blocks(SERVER, "location")
SERVER_LEVEL = re.sub(r"location\s[^{]*\{", "", SERVER)
for _body in LOCATIONS.values():
    SERVER_LEVEL = SERVER_LEVEL.replace(_body, "")


def _directives(block: str, name: str) -> list[str]:
    """The arguments of every ``name ...;`` directly in ``block``."""
    return re.findall(rf"(?m)^\s*{name}\s+([^;]*);", block)


def _bytes(size: str) -> int:
    match = re.fullmatch(r"(\d+)([kKmM]?)", size)
    assert match is not None, size
    number, unit = match.groups()
    return int(number) * {"": 1, "k": 1024, "m": 1024 * 1024}[unit.lower()]


def _acl_commands() -> set[str]:
    """The commands the entrypoint's ACL grants the service's Redis user."""
    script = REDIS_ENTRYPOINT.read_text()
    match = re.search(r'service_commands="([^"]*)"', script)
    assert match is not None
    granted = match.group(1).split()
    assert all(c.startswith("+") for c in granted)
    return {c[1:].upper() for c in granted}


def _strings(value: Any) -> Iterator[str]:
    if isinstance(value, str):
        yield value
    elif isinstance(value, dict):
        for v in value.values():
            yield from _strings(v)
    elif isinstance(value, list):
        for v in value:
            yield from _strings(v)


def test_redis_is_locked_down():
    redis = SERVICES["redis"]
    command = redis["command"]
    assert redis["entrypoint"] == ["sh", "/usr/local/bin/hynn-redis-entrypoint"]
    assert "./redis-entrypoint.sh:/usr/local/bin/hynn-redis-entrypoint:ro" in redis["volumes"]
    assert command[command.index("--appendonly") + 1] == "yes"  # sessions survive a restart
    # A full store refuses writes (503 from the service), never evicts a session silently.
    assert command[command.index("--maxmemory-policy") + 1] == "noeviction"
    assert _bytes(command[command.index("--maxmemory") + 1].removesuffix("b")) > 0
    assert "ports" not in redis  # reached by the locators only, never from the host
    data = command[command.index("--dir") + 1]
    assert [v.split(":")[1] for v in redis["volumes"] if not v.startswith(".")] == [data]
    assert redis["user"].split(":")[0] not in ("0", "root")
    script = REDIS_ENTRYPOINT.read_text()
    assert "protected-mode yes" in script
    assert "user default on resetpass ~* &* +@all" in script  # no password: nobody logs in
    hynn = next(line for line in script.splitlines() if "user hynn on" in line)
    assert "#$(digest /run/secrets/redis_password)" in hynn  # a digest, not the password
    assert "resetkeys ~hynn:*" in hynn and "-@all" in script.split("user hynn on", 1)[1]
    assert not {"CONFIG", "FLUSHALL", "FLUSHDB", "KEYS", "ACL", "SCRIPT|FLUSH"} & _acl_commands()
    assert "requirepass" not in script  # the ACL file only, no password on a command line


def test_the_redis_acl_grants_every_command_the_service_sends():
    """A command the ACL lacks answers NOPERM (a 503 from the service): every one that
    service/ sends, from Python or in its Lua scripts, must be granted."""
    sent: set[str] = set()
    not_commands = {"pipeline", "execute", "register_script", "aclose", "close", "reset"}
    for path in (ROOT / "service").rglob("*.py"):
        source = path.read_text()
        sent |= {c.upper() for c in re.findall(r"redis\.p?call\(\s*['\"](\w+)['\"]", source)}
        for method in re.findall(r"\b(?:_redis|pipe)\.(\w+)\(", source):
            if method not in not_commands:
                sent.add({"delete": "DEL"}.get(method, method.upper()))
        if "register_script(" in source:  # redis-py's Script: EVALSHA, else SCRIPT LOAD
            sent |= {"EVALSHA", "SCRIPT|LOAD", "SCRIPT|EXISTS"}
    assert {"SET", "GET", "ZADD", "EVALSHA"} <= sent  # the scan finds the store's commands
    assert sent <= _acl_commands(), sorted(sent - _acl_commands())


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _start_redis(command: list[str], url: str) -> subprocess.Popen[bytes]:
    """The entrypoint's redis-server, once it answers (refusing a client without a login)."""
    import redis

    process = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)

    def refuses_anonymous() -> bool:
        if process.poll() is not None:
            raise AssertionError(f"the entrypoint's redis-server exited {process.returncode}")
        try:
            redis.Redis.from_url(url, socket_timeout=1).ping()
        except redis.AuthenticationError:
            return True
        return False  # answered without a login: not the entrypoint's ACL (yet)

    try:
        eventually(
            refuses_anonymous,
            timeout_s=15,
            what="the entrypoint's redis-server refusing a client without a login",
            interval_s=0.1,
            ignoring=(redis.ConnectionError,),
        )
    except BaseException:
        process.kill()
        raise
    return process


def test_the_redis_entrypoint_starts_redis_with_its_acl(tmp_path):
    """The real entrypoint (its paths moved under tmp) with this host's redis-server: nobody
    logs in as the default user, ``hynn`` runs only its commands on hynn:* keys, ``admin``
    everything; and a transaction is still there after a restart (the append-only file is
    replayed as the default user)."""
    need(shutil.which("redis-server") is not None, "redis-server (apt-get install redis-server)")
    import redis

    secrets = tmp_path / "secrets"
    secrets.mkdir()
    (secrets / "redis_password").write_text("service-pass\n")
    (secrets / "redis_admin_password").write_text("admin-pass\n")
    script = REDIS_ENTRYPOINT.read_text().replace("/run/hynn-redis", str(tmp_path / "conf"))
    (tmp_path / "entrypoint.sh").write_text(script.replace("/run/secrets", str(secrets)))
    port = _free_port()
    url = f"redis://127.0.0.1:{port}/0"
    command = ["sh", str(tmp_path / "entrypoint.sh"), "--port", str(port), "--bind", "127.0.0.1"]
    command += ["--dir", str(tmp_path), "--appendonly", "yes", "--save", ""]
    command += ["--maxmemory", "64mb", "--maxmemory-policy", "noeviction"]
    process = _start_redis(command, url)
    try:
        acl = (tmp_path / "conf" / "users.acl").read_text()
        assert "service-pass" not in acl and "admin-pass" not in acl
        for password in ("", "service-pass", "admin-pass"):
            with pytest.raises(redis.AuthenticationError):
                redis.Redis.from_url(url, username="default", password=password).ping()
        service = redis.Redis.from_url(url, username="hynn", password="service-pass")
        assert service.set("hynn:x", "1") and service.incr("hynn:n") == 1
        assert service.eval("return redis.call('GET', KEYS[1])", 1, "hynn:x") == b"1"
        with service.pipeline(transaction=True) as pipe:  # MULTI/EXEC, as the store writes
            pipe.set("hynn:session", "kept")
            pipe.zadd("hynn:sessions", {"s": 1.0})
            pipe.execute()
        with pytest.raises(redis.exceptions.NoPermissionError):
            service.set("other", "1")  # outside hynn:*
        for denied in (("CONFIG", "GET", "maxmemory"), ("FLUSHALL",), ("KEYS", "*")):
            with pytest.raises(redis.exceptions.NoPermissionError):
                service.execute_command(*denied)
        admin = redis.Redis.from_url(url, username="admin", password="admin-pass")
        assert admin.config_get("maxmemory")["maxmemory"] == str(64 * 1024 * 1024)
        assert admin.config_get("maxmemory-policy")["maxmemory-policy"] == "noeviction"
        process.terminate()  # as `docker stop` does: the append-only file flushed
        process.wait(10)
        process = _start_redis(command, url)
        assert service.get("hynn:session") == b"kept" and service.zscore("hynn:sessions", "s")
    finally:
        process.terminate()
        process.wait(10)


def test_api_keys_are_on_and_every_secret_is_a_generated_file():
    locator = SERVICES["locator"]
    environment = locator["environment"]
    assert environment["HYNN_API_KEYS_FILE"] == "/run/secrets/hynn_api_keys"
    assert environment["HYNN_REDIS_PASSWORD_FILE"] == "/run/secrets/redis_password"
    assert environment["HYNN_ADMIN_KEYS_FILE"] == "/run/secrets/hynn_admin_keys"
    assert "HYNN_API_KEYS" not in environment and "--api-key" not in locator["command"]
    assert "HYNN_ADMIN_KEYS" not in environment and "--admin-keys" not in locator["command"]
    assert set(locator["secrets"]) == {"hynn_api_keys", "hynn_admin_keys", "redis_password"}
    assert set(SERVICES["redis"]["secrets"]) == {"redis_password", "redis_admin_password"}
    simulator = SERVICES["simulator"]
    assert simulator["secrets"] == ["simulator_api_key"]
    for command in (simulator["command"], TEST_OVERRIDE["services"]["simulator"]["command"]):
        assert command[command.index("--api-key-file") + 1] == "/run/secrets/simulator_api_key"
        assert "--api-key" not in command
    assert set(COMPOSE["secrets"]) == set(SECRETS)
    for name, secret in COMPOSE["secrets"].items():
        # Files outside the repository, made by whoever runs the topology: never committed.
        assert secret["file"].startswith("${HYNN_SECRETS_DIR:?"), name
        assert secret["file"].endswith(f"}}/{name}"), name
        assert f'"$HYNN_SECRETS_DIR/{name}"' in COMPOSE_TEST, name


def test_no_secret_is_in_a_command_url_or_environment():
    """`docker inspect` shows commands, entrypoints, environment and health checks: none holds
    a password or key, or a variable that could put one there."""
    images = {"HYNN_PYTHON_IMAGE", "HYNN_REDIS_IMAGE", "HYNN_NGINX_IMAGE", "HYNN_PROMETHEUS_IMAGE"}
    for services in (SERVICES, TEST_OVERRIDE["services"]):
        for name, service in services.items():
            for key in ("command", "entrypoint", "environment", "healthcheck", "build"):
                for text in _strings(service.get(key, [])):
                    assert set(re.findall(r"\$\{(\w+)", text)) <= images, (name, key, text)
                    assert not re.search(r"requirepass|--pass\b|\s-a\s|redis://[^@/]*:", text)
                    assert text != "--api-key", (name, text)  # a key's value would follow
            assert "REDISCLI_AUTH" not in service.get("environment", {}), name


@pytest.mark.parametrize("name", list(SERVICES))
def test_every_container_is_unprivileged_read_only_and_limited(name):
    service = SERVICES[name]
    assert service["cap_drop"] == ["ALL"]
    assert service["security_opt"] == ["no-new-privileges:true"]
    assert service["read_only"] is True
    assert all(t.startswith("/") for t in service["tmpfs"])  # where the process writes
    assert re.fullmatch(r"\d+[mg]", service["mem_limit"])
    assert 16 <= service["pids_limit"] <= 4096
    expected = "unless-stopped" if name in LONG_RUNNING else "no"
    assert service["restart"] == expected
    user = service.get("user")
    if user is None:  # the image's user: the Dockerfile's targets run as uid 10001
        target = service.get("build", {}).get("target") or "train"
        assert "USER 10001" in DOCKERFILE.split(f"AS {target}", 1)[1].split("\nFROM ", 1)[0]
    else:
        assert user.split(":")[0] not in ("0", "root")


def test_prometheus_scrapes_inside_the_network_only():
    """Its configuration and rules mounted read-only, its TSDB on a volume, no host port
    (tests/test_prometheus_rules.py checks the configuration itself)."""
    prometheus = SERVICES["prometheus"]
    assert prometheus["image"].startswith("${HYNN_PROMETHEUS_IMAGE:-prom/prometheus:v")
    assert "base_image HYNN_PROMETHEUS_IMAGE " in COMPOSE_TEST  # a stand-in where Hub is away
    assert "ports" not in prometheus
    assert "./prometheus:/etc/prometheus:ro" in prometheus["volumes"]
    assert (DOCKER / "prometheus" / "prometheus.yml").is_file()
    command = prometheus["command"]
    assert "--config.file=/etc/prometheus/prometheus.yml" in command
    tsdb = next(a for a in command if a.startswith("--storage.tsdb.path="))
    assert f"prometheus:{tsdb.split('=', 1)[1]}" in prometheus["volumes"]
    assert any(a.startswith("--storage.tsdb.retention.size=") for a in command)
    assert prometheus["depends_on"] == {"locator": {"condition": "service_started"}}


def test_the_proxy_hides_operator_routes():
    hidden = [
        args.split(None, 1)[1]
        for args, body in LOCATIONS.items()
        if args.startswith("~") and re.search(r"return 404 ", body)
    ]
    assert len(hidden) == 1
    pattern = re.compile(hidden[0])
    for route in (
        "/metrics",
        "/admin/models/reload",
        "/docs",
        "/redoc",
        "/openapi.json",
        "/docs/oauth2-redirect",
    ):
        assert pattern.search(route), route
    for route in ("/locate", "/locate/batch", "/sessions", "/readyz", "/ui", "/live", "/models"):
        assert not pattern.search(route), route


def test_the_proxy_limits_each_client_address():
    http = NGINX
    assert re.search(r"limit_conn_zone \$binary_remote_addr zone=(\w+):", http)
    assert re.search(r"limit_req_zone \$binary_remote_addr zone=(\w+):\w+ rate=\d+r/s;", http)
    assert _directives(SERVER_LEVEL, "limit_conn") and _directives(SERVER_LEVEL, "limit_req")
    for name in ("limit_conn_status", "limit_req_status"):
        assert _directives(http, name) == ["429"]
    assert "@too_many" in _directives(SERVER_LEVEL, "error_page")[0]
    assert "add_header Retry-After" in LOCATIONS["@too_many"]
    for name in ("client_header_timeout", "client_body_timeout"):
        assert _directives(http, name) and int(_directives(http, name)[0].rstrip("s")) <= 30
    # Body limits per route, the same as the service's own.
    settings = Settings()
    assert _bytes(_directives(http, "client_max_body_size")[0]) == settings.max_small_body_bytes
    frame = _directives(LOCATIONS["= /locate"], "client_max_body_size")
    assert _bytes(frame[0]) == settings.max_frame_body_bytes
    batch = _directives(LOCATIONS["= /locate/batch"], "client_max_body_size")
    assert _bytes(batch[0]) == settings.max_body_bytes


def test_the_proxy_retries_elsewhere_only_what_cannot_double_an_effect():
    # A request not yet sent is tried on the other replica everywhere; one already sent only
    # on the frame routes (idempotent per session, timestamp and features), never a new
    # session, a reset or odometry (the routes under `location /`).
    assert _directives(SERVER_LEVEL, "proxy_next_upstream") == ["error timeout http_502"]
    for args, body in LOCATIONS.items():
        retries = " ".join(_directives(body, "proxy_next_upstream"))
        if args in ("= /locate", "= /locate/batch"):
            assert re.search(r"\berror\b.*\bnon_idempotent\b", retries), args
        else:
            assert "non_idempotent" not in retries, args
    assert re.search(r"proxy_connect_timeout 1s;", SERVER_LEVEL)
    # The name is resolved at run time (a variable in proxy_pass), every few seconds.
    assert re.search(r"resolver 127\.0\.0\.11 valid=\d+s", NGINX)
    assert "set $locator http://locator:" in SERVER_LEVEL
    for args, body in LOCATIONS.items():
        assert args.startswith(("~", "@")) or "proxy_pass $locator;" in body, args
    # The service sees the client's address, not a forwarded header the client made up.
    assert "$proxy_add_x_forwarded_for" not in NGINX


def test_the_proxy_runs_unprivileged_on_a_read_only_root():
    proxy = SERVICES["proxy"]
    assert proxy["entrypoint"] == ["nginx"] and proxy["command"][:2] == ["-e", "stderr"]
    assert _directives(NGINX, "pid") == ["/tmp/nginx.pid"]
    assert not _directives(NGINX, "user")  # it never switches users: no capability needed
    for name in ("client_body_temp_path", "proxy_temp_path"):
        assert _directives(NGINX, name)[0].startswith("/tmp/")
    assert any(t.startswith("/tmp") for t in proxy["tmpfs"])


def test_docker_compose_validates_the_files(tmp_path):
    tool = _require_tool("docker-compose")
    files = ["-f", str(DOCKER / "docker-compose.yml"), "-f", str(DOCKER / "compose.test.yml")]
    env = {k: v for k, v in os.environ.items() if k != "HYNN_SECRETS_DIR"}
    refused = subprocess.run(
        [tool, *files, "config", "-q"], capture_output=True, text=True, env=env
    )
    assert refused.returncode != 0 and "HYNN_SECRETS_DIR" in refused.stderr  # no default
    for name in SECRETS:
        (tmp_path / name).write_text("not-a-real-one\n")
    env["HYNN_SECRETS_DIR"] = str(tmp_path)
    result = subprocess.run([tool, *files, "config"], capture_output=True, text=True, env=env)
    assert result.returncode == 0, result.stderr
    assert "not-a-real-one" not in result.stdout
    merged = yaml.safe_load(result.stdout)["services"]
    for name in LONG_RUNNING:
        assert merged[name]["restart"] == "unless-stopped", name
        assert merged[name]["read_only"] is True and merged[name]["cap_drop"] == ["ALL"], name


def test_the_scripts_parse():
    assert subprocess.run(["sh", "-n", str(REDIS_ENTRYPOINT)]).returncode == 0
    assert subprocess.run(["bash", "-n", str(DOCKER / "compose-test.sh")]).returncode == 0


def test_hadolint_passes_the_dockerfile():
    tool = _require_tool("hadolint")
    result = subprocess.run([tool, str(DOCKER / "Dockerfile")], capture_output=True, text=True)
    assert result.returncode == 0, result.stdout + result.stderr


def test_the_proxy_passes_websocket_upgrades_for_stream():
    block = LOCATIONS["= /stream"]
    assert "proxy_set_header Upgrade $http_upgrade;" in block
    assert 'proxy_set_header Connection "upgrade";' in block
    assert "proxy_http_version 1.1;" in SERVER_LEVEL
