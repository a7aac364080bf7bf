#!/usr/bin/env bash
# `make compose-test`: build both images and run the docker-compose topology with its fault drills
# (tests/compose/test_compose.py), then the same topology as a Docker Swarm stack on a one-node
# swarm with its rolling upgrades (tests/compose/test_swarm.py: it joins and leaves the swarm).
# Installs the engine when absent, and makes local stand-ins for the official base images only
# when they cannot be pulled (Docker Hub unreachable): Debian bookworm root file systems from
# Debian's packages, imported as images.
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-.venv/bin/python}
log() { printf 'compose-test: %s\n' "$*" >&2; }

# --- the engine ---------------------------------------------------------------------------
need=()
command -v dockerd >/dev/null || need+=(docker.io)
command -v docker-compose >/dev/null || need+=(docker-compose)
command -v mmdebstrap >/dev/null || need+=(mmdebstrap)
if ((${#need[@]})); then
    log "installing ${need[*]}"
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${need[@]}" >/dev/null
fi
# BuildKit without buildx: Debian's client talks to the daemon's built-in BuildKit; a client
# that wants the buildx plugin for it is used only when the plugin is there.
DOCKER=docker
if ! docker buildx version >/dev/null 2>&1 && [ -x /usr/bin/docker ]; then DOCKER=/usr/bin/docker; fi
export DOCKER
if ! "$DOCKER" info >/dev/null 2>&1; then
    log "starting dockerd"
    (dockerd >/tmp/hynn-dockerd.log 2>&1 &)
    for _ in $(seq 60); do "$DOCKER" info >/dev/null 2>&1 && break; sleep 1; done
    "$DOCKER" info >/dev/null 2>&1 || { log "dockerd did not start: see /tmp/hynn-dockerd.log"; exit 1; }
fi

# --- base images: the official ones, else stand-ins from Debian packages -----------------
base_image() {  # VARIABLE OFFICIAL STANDIN DEBIAN-PACKAGES [MMDEBSTRAP-OPTION...]
    local var=$1 official=$2 standin=$3 packages=$4
    shift 4
    if "$DOCKER" image inspect "$official" >/dev/null 2>&1 \
        || timeout 60 "$DOCKER" pull -q "$official" >/dev/null 2>&1; then
        export "$var=$official"
        return
    fi
    if ! "$DOCKER" image inspect "$standin" >/dev/null 2>&1; then
        log "$official cannot be pulled: making $standin from Debian packages ($packages)"
        mmdebstrap --quiet --variant=minbase --include="$packages" "$@" bookworm - \
            | "$DOCKER" import - "$standin" >/dev/null
    fi
    export "$var=$standin"
}
base_image HYNN_PYTHON_IMAGE python:3.11-slim-bookworm hynn-standin/python:3.11 \
    python3,python3-venv,ca-certificates
# Redis runs as uid 999 with its data in /data, as in the official image.
base_image HYNN_REDIS_IMAGE redis:7-bookworm hynn-standin/redis:7-data redis-server,redis-tools \
    --customize-hook='mkdir -p "$1/data" && chown 999:999 "$1/data"'
base_image HYNN_NGINX_IMAGE nginx:1.27-alpine hynn-standin/nginx:1.27 nginx-light
# The official image is pinned to Debian's version (2.42), whose promtool tests the rules in
# `make test`. The TSDB in /prometheus, owned by nobody, as in the official image.
base_image HYNN_PROMETHEUS_IMAGE prom/prometheus:v2.42.0 hynn-standin/prometheus:2.42 prometheus \
    --customize-hook='mkdir -p "$1/prometheus" && chown 65534:65534 "$1/prometheus"'
log "base images: $HYNN_PYTHON_IMAGE, $HYNN_REDIS_IMAGE, $HYNN_NGINX_IMAGE, $HYNN_PROMETHEUS_IMAGE"

# --- images -------------------------------------------------------------------------------
# A CPU build of torch for the train image: PyTorch's CPU index, or (where it cannot be
# reached) the one pip finds on this host.
torch_index=https://download.pytorch.org/whl/cpu
if ! timeout 10 "$PYTHON" -c "import urllib.request as u; u.urlopen('$torch_index/', timeout=8)" 2>/dev/null; then
    torch_index=
    if ! ls docker/wheels/torch-*+cpu-*.whl >/dev/null 2>&1; then
        "$PYTHON" -m pip download --quiet --no-deps --only-binary :all: -d docker/wheels torch==2.13.0
    fi
    ls docker/wheels/torch-*+cpu-*.whl >/dev/null 2>&1 \
        || { log "no CPU build of torch: PyTorch's index is unreachable and pip found none"; exit 1; }
fi
secret=()
[ -s /etc/ssl/certs/ca-certificates.crt ] && secret=(--secret id=pip_cert,src=/etc/ssl/certs/ca-certificates.crt)
for target in runtime train; do
    start=$(date +%s)
    DOCKER_BUILDKIT=1 "$DOCKER" build --quiet -f docker/Dockerfile --target "$target" \
        --build-arg BASE_IMAGE="$HYNN_PYTHON_IMAGE" --build-arg TORCH_INDEX_URL="$torch_index" \
        "${secret[@]}" -t "hynn-locate:$target" . >/dev/null
    size=$("$DOCKER" image inspect -f '{{.Size}}' "hynn-locate:$target")
    log "built hynn-locate:$target in $(($(date +%s) - start)) s, $((size / 1000000)) MB"
done

# --- secrets: made for this run, never committed, removed at the end -----------------------
# A directory only its owner can enter; the files in it readable by the containers' unprivileged
# users (each is bind-mounted into the containers that name it, at /run/secrets/NAME).
HYNN_SECRETS_DIR=$(mktemp -d /tmp/hynn-secrets.XXXXXX)
export HYNN_SECRETS_DIR
trap 'rm -rf "$HYNN_SECRETS_DIR"' EXIT
token() { "$PYTHON" -c 'import secrets; print(secrets.token_hex(24))'; }
simulator_key=$(token)
# The simulator's key and two fleets' for the drills (tests/compose reads this file).
printf '%s\n' "simulator:$simulator_key" "fleet-a:$(token)" "fleet-b:$(token)" \
    >"$HYNN_SECRETS_DIR/hynn_api_keys"
printf '%s\n' "$simulator_key" >"$HYNN_SECRETS_DIR/simulator_api_key"
# An operator's key for the replicas' POST /admin/models/reload (the rolling-upgrade drill).
printf '%s\n' "ops:$(token)" >"$HYNN_SECRETS_DIR/hynn_admin_keys"
token >"$HYNN_SECRETS_DIR/redis_password"
token >"$HYNN_SECRETS_DIR/redis_admin_password"
chmod 0444 "$HYNN_SECRETS_DIR"/*

# --- the topology and its drills, in compose and as a swarm stack --------------------------
export HYNN_COMPOSE_TEST=1
"$PYTHON" -m pytest -m compose tests/compose "$@"
