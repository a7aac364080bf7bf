# The whole system on one host:
#   HYNN_REDIS_PASSWORD=... docker compose -f docker/docker-compose.yml up
#   trainer   one-shot: synthesise the default store and train the four bundles into volumes
#   redis     the session store shared by every locator worker and replica (password, AOF)
#   locator   the service, 2 replicas x 2 uvicorn workers, sessions in Redis
#   proxy     nginx in front of the replicas: the only published port (loopback)
#   simulator runs the experiment grid against the proxy, writes ./results/report.md
# Base images can be swapped for local stand-ins (docker/compose-test.sh does so where Docker Hub
# cannot be reached): HYNN_PYTHON_IMAGE, HYNN_REDIS_IMAGE, HYNN_NGINX_IMAGE.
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

  redis:
    image: ${HYNN_REDIS_IMAGE:-redis:7-bookworm}
    # Explicit, not an image default: a password, protected mode on, the append-only file on a
    # volume (a restart keeps every session), and no host port: only the locators reach it.
    command:
      - redis-server
      - --requirepass
      - ${HYNN_REDIS_PASSWORD:?set HYNN_REDIS_PASSWORD}
      - --protected-mode
      - "yes"
      - --bind
      - 0.0.0.0
      - --dir
      - /data
      - --appendonly
      - "yes"
      - --save
      - ""
    environment:
      REDISCLI_AUTH: ${HYNN_REDIS_PASSWORD:?set HYNN_REDIS_PASSWORD}
    volumes:
      - redis:/data
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 2s
      timeout: 3s
      retries: 30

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
      HYNN_SESSION_STORE: redis://:${HYNN_REDIS_PASSWORD:?set HYNN_REDIS_PASSWORD}@redis:6379/0
      HYNN_MAX_BATCH: "32"
      HYNN_MAX_WAIT_MS: "2"
    volumes:
      - models:/models:ro
    expose:
      - "8000"
    deploy:
      replicas: 2
    depends_on:
      trainer:
        condition: service_completed_successfully
      redis:
        condition: service_healthy

  proxy:
    image: ${HYNN_NGINX_IMAGE:-nginx:1.27-alpine}
    command: ["nginx", "-g", "daemon off;"]
    volumes:
      - ./nginx.conf:/etc/nginx/nginx.conf:ro
    ports:
      - "127.0.0.1:8080:8080"
    depends_on:
      locator:
        condition: service_healthy

  simulator:
    <<: *train-image
    command:
      - hynn
      - simulate
      - --url
      - http://proxy:8080
      - --store
      - /data/ula-20mm
      - --out
      - /results
    volumes:
      - data:/data:ro
      - ../results:/results
    depends_on:
      proxy:
        condition: service_started

volumes:
  data:
  models:
  redis:
