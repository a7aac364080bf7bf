# The whole system on one host: `docker compose -f docker/docker-compose.yml up`
#   trainer   one-shot: synthesise the default store and train the four bundles into volumes
#   redis     the session store shared by every locator worker and replica
#   locator   the service, 2 replicas x 2 uvicorn workers, sessions in Redis
#   proxy     nginx in front of the replicas (round robin): the only published port
#   simulator runs the experiment grid against the proxy, writes ./results/report.md
x-train-image: &train-image
  build:
    context: ..
    dockerfile: docker/Dockerfile
    target: train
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
    image: redis:7-bookworm
    command: ["redis-server", "--save", "60", "1", "--appendonly", "yes"]
    volumes:
      - redis:/data
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s
      timeout: 3s
      retries: 10

  locator:
    build:
      context: ..
      dockerfile: docker/Dockerfile
      target: runtime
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
      - --session-store
      - redis://redis:6379/0
    environment:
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
    image: nginx:1.27-alpine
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
