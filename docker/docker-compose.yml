# The whole system on one host:
#   HYNN_SECRETS_DIR=/path/to/secrets docker compose -f docker/docker-compose.yml up
#   trainer   one-shot: synthesise the default store and train the four bundles into volumes
#   redis     the session store shared by every locator worker and replica (ACL users, AOF)
#   locator   the service, 2 replicas x 2 uvicorn workers, sessions in Redis, API keys on
#   proxy     nginx in front of the replicas: the only published port (loopback)
#   prometheus scrapes every replica, records per-model figures and evaluates the alert rules
#   simulator runs the experiment grid against the proxy, writes ./results/report.md
# HYNN_SECRETS_DIR holds one file per secret below, never committed (docker/compose-test.sh
# makes them in a temporary directory):
#   hynn_api_keys         the service's API keys, one ID:KEY a line (the ID owns the sessions)
#   hynn_admin_keys       operators' keys for POST /admin/models/reload, one ID:KEY a line
#   simulator_api_key     the KEY the simulator sends (one of the keys above)
#   redis_password        Redis user `hynn`, the service's
#   redis_admin_password  Redis user `admin`, for operators (docker compose exec redis ...)
# No password or key is on a command line, in an environment variable or in a URL: `docker
# inspect` shows none. Every container runs unprivileged (no capabilities, no setuid gains) on
# a read-only root file system with tmpfs where it writes, within memory and process limits.
# Base images can be swapped for local stand-ins (docker/compose-test.sh does so where Docker Hub
# cannot be reached): HYNN_PYTHON_IMAGE, HYNN_REDIS_IMAGE, HYNN_NGINX_IMAGE, HYNN_PROMETHEUS_IMAGE.
x-train-image: &train-image
  build:
    context: ..
    dockerfile: docker/Dockerfile
    target: train
    args:
      BASE_IMAGE: ${HYNN_PYTHON_IMAGE:-python:3.11-slim-bookworm}
  image: hynn-locate:train

services:
  trainer:
    <<: *train-image
    command:
      - hynn
      - demo
      - --stages
      - prepare
      - --data
      - /data/ula-20mm
      - --models
      - /models
    volumes:
      - data:/data
      - models:/models
    restart: "no"  # one-shot: the locators start once it has finished
    read_only: true
    tmpfs:
      - /tmp:exec,size=1g
      - /home/hynn:size=64m
    cap_drop: [ALL]
    security_opt: ["no-new-privileges:true"]
    mem_limit: 8g
    pids_limit: 1024

  redis:
    image: ${HYNN_REDIS_IMAGE:-redis:7-bookworm}
    # The entrypoint writes redis.conf and the ACL (users.acl) from the secrets into a tmpfs:
    # user `hynn` reaches keys under hynn:* with the service's commands only, `admin` all, and
    # the default user is off. Protected mode on, the append-only file on a volume (a restart
    # keeps every session), and no host port: only the locators reach it. A full store refuses
    # writes (noeviction: the service answers 503), never drops a session to make room.
    user: "999:999"
    entrypoint: ["sh", "/usr/local/bin/hynn-redis-entrypoint"]
    command:
      - --dir
      - /data
      - --appendonly
      - "yes"
      - --save
      - ""
      - --maxmemory
      - 256mb
      - --maxmemory-policy
      - noeviction
    secrets:
      - redis_password
      - redis_admin_password
    volumes:
      - redis:/data
      - ./redis-entrypoint.sh:/usr/local/bin/hynn-redis-entrypoint:ro
    healthcheck:
      test:
        - CMD-SHELL
        - REDISCLI_AUTH="$$(cat /run/secrets/redis_password)" redis-cli --user hynn ping | grep -q PONG
      interval: 2s
      timeout: 3s
      retries: 30
    restart: unless-stopped
    read_only: true
    tmpfs:
      - /run/hynn-redis:size=1m,mode=0700,uid=999,gid=999
      - /tmp:size=16m
    cap_drop: [ALL]
    security_opt: ["no-new-privileges:true"]
    mem_limit: 512m  # maxmemory and room for the append-only file's rewrite
    pids_limit: 64

  locator:
    build:
      context: ..
      dockerfile: docker/Dockerfile
      target: runtime
      args:
        BASE_IMAGE: ${HYNN_PYTHON_IMAGE:-python:3.11-slim-bookworm}
    image: hynn-locate:runtime
    command:
      - hynn
      - serve
      - --host
      - 0.0.0.0
      - --port
      - "8000"
      - --models
      - /models
      - --workers
      - "2"
    environment:
      HYNN_SESSION_STORE: redis://hynn@redis:6379/0
      HYNN_REDIS_PASSWORD_FILE: /run/secrets/redis_password
      HYNN_API_KEYS_FILE: /run/secrets/hynn_api_keys
      HYNN_ADMIN_KEYS_FILE: /run/secrets/hynn_admin_keys
      HYNN_MAX_BATCH: "32"
      HYNN_MAX_WAIT_MS: "2"
    secrets:
      - hynn_api_keys
      - hynn_admin_keys
      - redis_password
    volumes:
      - models:/models:ro  # a new version is written by another container (a rolling upgrade)
    expose:
      - "8000"
    deploy:
      replicas: 2
    depends_on:
      trainer:
        condition: service_completed_successfully
      redis:
        condition: service_healthy
    restart: unless-stopped
    read_only: true
    tmpfs:
      - /tmp:size=64m
    cap_drop: [ALL]
    security_opt: ["no-new-privileges:true"]
    mem_limit: 2g
    pids_limit: 512

  proxy:
    image: ${HYNN_NGINX_IMAGE:-nginx:1.27-alpine}
    # nginx itself, not the image's entrypoint scripts; as `nobody`, so that it needs no
    # capability (it never switches users); errors to stderr from the first line on.
    user: "65534:65534"
    entrypoint: ["nginx"]
    command: ["-e", "stderr", "-g", "daemon off;"]
    volumes:
      - ./nginx.conf:/etc/nginx/nginx.conf:ro
    ports:
      - "127.0.0.1:8080:8080"
    depends_on:
      locator:
        condition: service_healthy
    restart: unless-stopped
    read_only: true
    tmpfs:
      - /tmp:size=64m
      - /var/cache/nginx:size=1m,mode=0700,uid=65534,gid=65534  # the official image's temp paths
      - /var/lib/nginx:size=1m,mode=0700,uid=65534,gid=65534  # Debian's
    cap_drop: [ALL]
    security_opt: ["no-new-privileges:true"]
    mem_limit: 256m
    pids_limit: 64

  prometheus:
    image: ${HYNN_PROMETHEUS_IMAGE:-prom/prometheus:v2.42.0}
    # Scrapes every locator replica (found in Docker's DNS) and evaluates the rules in
    # docker/prometheus/rules (docs/deployment.md, "Monitoring"). No host port: reach its UI
    # and API from inside the network (docker compose exec), or publish 127.0.0.1:9090.
    user: "65534:65534"
    entrypoint: ["prometheus"]
    command:
      - --config.file=/etc/prometheus/prometheus.yml
      - --storage.tsdb.path=/prometheus
      - --storage.tsdb.retention.time=15d
      - --storage.tsdb.retention.size=1GB
      - --web.listen-address=:9090
    volumes:
      - ./prometheus:/etc/prometheus:ro
      - prometheus:/prometheus
    expose:
      - "9090"
    depends_on:
      locator:
        condition: service_started
    restart: unless-stopped
    read_only: true
    tmpfs:
      - /tmp:size=16m
    cap_drop: [ALL]
    security_opt: ["no-new-privileges:true"]
    mem_limit: 1g
    pids_limit: 256

  simulator:
    <<: *train-image
    # The API key is read from its secret file (never on a command line).
    command:
      - hynn
      - simulate
      - --api-key-file
      - /run/secrets/simulator_api_key
      - --url
      - http://proxy:8080
      - --store
      - /data/ula-20mm
      - --out
      - /results
    secrets:
      - simulator_api_key
    volumes:
      - data:/data:ro
      - ../results:/results
    depends_on:
      proxy:
        condition: service_started
    restart: "no"
    read_only: true
    tmpfs:
      - /tmp:size=256m
      - /home/hynn:size=64m
    cap_drop: [ALL]
    security_opt: ["no-new-privileges:true"]
    mem_limit: 2g
    pids_limit: 256

secrets:
  hynn_api_keys:
    file: ${HYNN_SECRETS_DIR:?set HYNN_SECRETS_DIR (the secret files, see the top of this file)}/hynn_api_keys
  hynn_admin_keys:
    file: ${HYNN_SECRETS_DIR:?set HYNN_SECRETS_DIR (the secret files, see the top of this file)}/hynn_admin_keys
  simulator_api_key:
    file: ${HYNN_SECRETS_DIR:?set HYNN_SECRETS_DIR (the secret files, see the top of this file)}/simulator_api_key
  redis_password:
    file: ${HYNN_SECRETS_DIR:?set HYNN_SECRETS_DIR (the secret files, see the top of this file)}/redis_password
  redis_admin_password:
    file: ${HYNN_SECRETS_DIR:?set HYNN_SECRETS_DIR (the secret files, see the top of this file)}/redis_admin_password

volumes:
  data:
  models:
  redis:
  prometheus:
