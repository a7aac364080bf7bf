# Alerts of the compose topology. The thresholds and why: docs/deployment.md, "Monitoring".
groups:
  - name: hynn-alerts
    rules:
      # A replica that Docker's DNS names but that does not answer its scrape.
      - alert: HynnReplicaDown
        expr: up{job="hynn-locator"} == 0
        for: 2m
        labels:
          severity: page
        annotations:
          summary: "locator replica {{ $labels.instance }} does not answer /metrics"
          description: "Its scrapes have failed for 2 minutes: hung, overloaded, or stopped."

      # Fewer replicas answering than the compose file runs (deploy.replicas: 2). Docker's DNS
      # drops a stopped container, so a dead replica leaves no target behind it.
      - alert: HynnReplicasMissing
        expr: >
          count(up{job="hynn-locator"} == 1) < 2
          or absent(up{job="hynn-locator"} == 1)
        for: 2m
        labels:
          severity: page
        annotations:
          summary: "fewer than 2 locator replicas answer"
          description: "Fewer than 2 replicas have answered their scrapes for 2 minutes."

      # The documented latency of a frame: one robot's stay under 20 ms (README, "Limitations").
      - alert: HynnLocateLatencyHigh
        expr: model:hynn_locate_latency_seconds:p99_5m > 0.020
        for: 10m
        labels:
          severity: ticket
        annotations:
          summary: "p99 of /locate for {{ $labels.model }} over its 20 ms target"
          description: "The server-side p99 of /locate is {{ $value | humanizeDuration }}."

      # Every failed store call is a 503 counted as a refusal with this reason.
      - alert: HynnSessionStoreUnavailable
        expr: sum(rate(hynn_refusals_total{reason="store_unavailable"}[2m])) > 0
        for: 1m
        labels:
          severity: page
        annotations:
          summary: "the session store (Redis) fails the locators' calls"
          description: "{{ $value | humanize }} failed store calls a second: session routes answer 503."

      # A calibrated model's mean NIS is about 2, less when its fixes err alike along a route
      # (docs/decisions/016-model-health-nis.md); at least 50 accepted fixes in the window.
      - alert: HynnModelNisDrift
        expr: >
          (model:hynn_fix_nis:mean5m < 0.5 or model:hynn_fix_nis:mean5m > 3)
          and on (model) model:hynn_fixes_accepted:rate5m * 300 >= 50
        for: 10m
        labels:
          severity: ticket
        annotations:
          summary: "{{ $labels.model }}'s mean NIS left [0.5, 3]"
          description: "Mean NIS {{ $value | humanize }} over 5 minutes, 2 or less while the model's stated errors hold."

      # A calibrated model's fixes are rejected about 1 % of the time (the gate is the
      # chi-square(2) 99 % quantile); at least 50 fixes in the window.
      - alert: HynnModelRejectionRateHigh
        expr: >
          model:hynn_fix_rejection:ratio5m > 0.05
          and on (model) model:hynn_fixes_gated:rate5m * 300 >= 50
        for: 10m
        labels:
          severity: ticket
        annotations:
          summary: "the gate rejects {{ $value | humanizePercentage }} of {{ $labels.model }}'s fixes"
          description: "Over 5 % of the fixes rejected for 10 minutes, about 1 % for a calibrated model."
