# The compose topology as a Docker Swarm stack (docs/deployment.md, "Beyond one host"):
#   docker stack deploy --resolve-image never -c docker/stack.yml hynn
# The same services as docker/docker-compose.yml (tests/compose/test_swarm.py checks that they
# agree), written for swarm: `docker stack deploy` refuses the compose file itself (its
# `mem_limit` and `depends_on` conditions are not in the stack format).
#   redis     the session store, pinned to a manager (its append-only file is on a local volume)
#   locator   2 replicas of a bundle image (HYNN_LOCATOR_IMAGE: the runtime image with the model
#             bundles in /models), rolled one at a time, the new one healthy before the old stops;
#             a new task that is not healthy in time rolls the service back
#   proxy     nginx, the only published port (8080, on the node it runs on)
#   prometheus scrapes every replica
# The images come from a registry every node can pull from (one node: local images). The
# secrets are HYNN_SECRETS_DIR's files, as for compose (the simulator's key aside); nginx's,
# Redis's and Prometheus's files are swarm configs, so that any node can run them.
# Every service resolves to its tasks' addresses (endpoint_mode: dnsrr), as in compose: nginx
# spreads the frames over the replicas and Prometheus scrapes each, with no virtual IP between.
version: "3.8"

x-hardened: &hardened
  read_only: true
  cap_drop: [ALL]

x-rolling: &rolling
  parallelism: 1
  delay: 2s
  order: start-first
  failure_action: rollback
  monitor: 10s
  max_failure_ratio: 0

services:
  redis:
    <<: *hardened
    image: ${HYNN_REDIS_IMAGE:-redis:7-bookworm}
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
    configs:
      - source: redis_entrypoint
        target: /usr/local/bin/hynn-redis-entrypoint
    volumes:
      - redis:/data
      - type: tmpfs
        target: /run/hynn-redis
        tmpfs: {size: 1048576}
      - type: tmpfs
        target: /tmp
        tmpfs: {size: 16777216}
    healthcheck:
      test:
        - CMD-SHELL
        - REDISCLI_AUTH="$$(cat /run/secrets/redis_password)" redis-cli --user hynn ping | grep -q PONG
      interval: 2s
      timeout: 3s
      retries: 30
    deploy:
      endpoint_mode: dnsrr
      replicas: 1
      placement:
        constraints: [node.role == manager]
      resources:
        limits: {memory: 512M}
      restart_policy: {condition: any, delay: 1s}

  locator:
    <<: *hardened
    image: ${HYNN_LOCATOR_IMAGE:?set HYNN_LOCATOR_IMAGE to the bundle image}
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
      - type: tmpfs
        target: /tmp
        tmpfs: {size: 67108864}
    # The image's check of /readyz, more often: a task counts as started once healthy, and one
    # whose bundles do not load is unhealthy within start_period + retries x interval.
    healthcheck:
      test:
        - CMD
        - python
        - -c
        - "import sys, urllib.request as u; sys.exit(u.urlopen('http://127.0.0.1:8000/readyz', timeout=2).status != 200)"
      interval: 2s
      timeout: 3s
      retries: 3
      start_period: 30s
    stop_grace_period: 10s
    deploy:
      endpoint_mode: dnsrr
      replicas: 2
      update_config: *rolling
      rollback_config:
        parallelism: 1
        delay: 0s
        order: start-first
        failure_action: pause
        monitor: 10s
      resources:
        limits: {memory: 2G}
      restart_policy: {condition: any, delay: 2s}

  proxy:
    <<: *hardened
    image: ${HYNN_NGINX_IMAGE:-nginx:1.27-alpine}
    user: "65534:65534"
    entrypoint: ["nginx"]
    command: ["-e", "stderr", "-g", "daemon off;"]
    configs:
      - source: nginx_conf
        target: /etc/nginx/nginx.conf
    volumes:
      - type: tmpfs
        target: /tmp
        tmpfs: {size: 67108864}
    ports:
      # On the node that runs the proxy (mode host: a dnsrr service has no routing mesh);
      # swarm binds every address of that node: a firewall or a load balancer in front.
      - target: 8080
        published: 8080
        protocol: tcp
        mode: host
    deploy:
      endpoint_mode: dnsrr
      replicas: 1
      resources:
        limits: {memory: 256M}
      restart_policy: {condition: any, delay: 1s}

  prometheus:
    <<: *hardened
    image: ${HYNN_PROMETHEUS_IMAGE:-prom/prometheus:v2.42.0}
    user: "65534:65534"
    entrypoint: ["prometheus"]
    command:
      - --config.file=/etc/prometheus/prometheus.yml
      - --storage.tsdb.path=/prometheus
      - --storage.tsdb.retention.time=15d
      - --storage.tsdb.retention.size=1GB
      - --web.listen-address=:9090
    configs:
      - source: prometheus_yml
        target: /etc/prometheus/prometheus.yml
      - source: prometheus_recording
        target: /etc/prometheus/rules/recording.yml
      - source: prometheus_alerts
        target: /etc/prometheus/rules/alerts.yml
    volumes:
      - prometheus:/prometheus
      - type: tmpfs
        target: /tmp
        tmpfs: {size: 16777216}
    deploy:
      endpoint_mode: dnsrr
      replicas: 1
      placement:
        constraints: [node.role == manager]  # its TSDB is on a local volume
      resources:
        limits: {memory: 1G}
      restart_policy: {condition: any, delay: 1s}

configs:
  redis_entrypoint:
    file: ./redis-entrypoint.sh
  nginx_conf:
    file: ./nginx.conf
  prometheus_yml:
    file: ./prometheus/prometheus.yml
  prometheus_recording:
    file: ./prometheus/rules/recording.yml
  prometheus_alerts:
    file: ./prometheus/rules/alerts.yml

secrets:
  hynn_api_keys:
    file: ${HYNN_SECRETS_DIR:?set HYNN_SECRETS_DIR to the folder of the secret files}/hynn_api_keys
  hynn_admin_keys:
    file: ${HYNN_SECRETS_DIR:?set HYNN_SECRETS_DIR to the folder of the secret files}/hynn_admin_keys
  redis_password:
    file: ${HYNN_SECRETS_DIR:?set HYNN_SECRETS_DIR to the folder of the secret files}/redis_password
  redis_admin_password:
    file: ${HYNN_SECRETS_DIR:?set HYNN_SECRETS_DIR to the folder of the secret files}/redis_admin_password

volumes:
  redis:
  prometheus:
