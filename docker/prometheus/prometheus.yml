# Prometheus for the compose topology (docker/docker-compose.yml mounts this folder at
# /etc/prometheus). It scrapes every locator replica's /metrics, found by the service name in
# Docker's DNS (a replica restarted at a new address is found again within the refresh), and
# evaluates the recording and alert rules in rules/ (unit-tested in tests/ by promtool,
# tests/test_prometheus_rules.py). /metrics needs no API key: nginx does not proxy it, so only
# containers on the topology's network reach it.
global:
  scrape_interval: 15s
  evaluation_interval: 15s
  external_labels:
    topology: hynn-compose

rule_files:
  - rules/*.yml

scrape_configs:
  - job_name: hynn-locator
    # Each replica runs two uvicorn workers behind one port; whichever answers a scrape sums
    # the counters of both (prometheus_client's multiprocess mode: docs/deployment.md,
    # "Monitoring"). Every 4 s, so that the 1-minute rates have several samples within the
    # compose drills' minutes of load.
    scrape_interval: 4s
    scrape_timeout: 3s
    metrics_path: /metrics
    dns_sd_configs:
      - names: [locator]
        type: A
        port: 8000
        refresh_interval: 5s
    relabel_configs:
      - source_labels: [__meta_dns_name]
        target_label: service

  - job_name: prometheus
    static_configs:
      - targets: ["localhost:9090"]
