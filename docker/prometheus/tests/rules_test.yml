# promtool test rules docker/prometheus/tests/rules_test.yml (tests/test_prometheus_rules.py runs
# it in `make test`). Series are sampled every 15 s, as a scrape would; each alert is shown
# firing on the series that should trip it and silent on its neighbours.
rule_files:
  - ../rules/recording.yml
  - ../rules/alerts.yml
evaluation_interval: 15s

tests:
  # --- recording rules: per model, over replicas and any extra label ---------------------
  - interval: 15s
    input_series:
      - series: 'hynn_frames_total{job="hynn-locator",instance="a:8000",model="ula-8",version="v1"}'
        values: '0+150x40'
      - series: 'hynn_frames_total{job="hynn-locator",instance="b:8000",model="ula-8",version="v2"}'
        values: '0+75x40'
      - series: 'hynn_frames_total{job="hynn-locator",instance="a:8000",model="ula-64"}'
        values: '0+15x40'
      # ula-8: 100 /locate requests per 15 s, all in (10, 20] ms; ula-64: in (20, 50] ms.
      # Other routes and the unlabelled model ("", e.g. /healthz) are left out.
      - series: 'hynn_http_request_duration_seconds_bucket{instance="a:8000",route="/locate",model="ula-8",le="0.01"}'
        values: '0x40'
      - series: 'hynn_http_request_duration_seconds_bucket{instance="a:8000",route="/locate",model="ula-8",le="0.02"}'
        values: '0+100x40'
      - series: 'hynn_http_request_duration_seconds_bucket{instance="a:8000",route="/locate",model="ula-8",le="+Inf"}'
        values: '0+100x40'
      - series: 'hynn_http_request_duration_seconds_bucket{instance="a:8000",route="/locate/batch",model="ula-8",le="0.02"}'
        values: '0x40'
      - series: 'hynn_http_request_duration_seconds_bucket{instance="a:8000",route="/locate/batch",model="ula-8",le="+Inf"}'
        values: '0+100x40'
      - series: 'hynn_http_request_duration_seconds_bucket{instance="b:8000",route="/locate",model="ula-64",le="0.02"}'
        values: '0x40'
      - series: 'hynn_http_request_duration_seconds_bucket{instance="b:8000",route="/locate",model="ula-64",le="0.05"}'
        values: '0+100x40'
      - series: 'hynn_http_request_duration_seconds_bucket{instance="b:8000",route="/locate",model="ula-64",le="+Inf"}'
        values: '0+100x40'
      - series: 'hynn_http_request_duration_seconds_bucket{instance="b:8000",route="/healthz",model="",le="+Inf"}'
        values: '0+100x40'
      # NIS: ula-8 mean 2 over two replicas, ula-64 mean 8.
      - series: 'hynn_fix_nis_sum{instance="a:8000",model="ula-8"}'
        values: '0+10x40'
      - series: 'hynn_fix_nis_count{instance="a:8000",model="ula-8"}'
        values: '0+4x40'
      - series: 'hynn_fix_nis_sum{instance="b:8000",model="ula-8"}'
        values: '0+10x40'
      - series: 'hynn_fix_nis_count{instance="b:8000",model="ula-8"}'
        values: '0+6x40'
      - series: 'hynn_fix_nis_sum{instance="a:8000",model="ula-64"}'
        values: '0+80x40'
      - series: 'hynn_fix_nis_count{instance="a:8000",model="ula-64"}'
        values: '0+10x40'
      # Rejections: ula-8 1 rejected per 10 accepted (1/11); ula-64 none yet (no series).
      - series: 'hynn_measurements_rejected_total{instance="a:8000",model="ula-8"}'
        values: '0+1x40'
      - series: 'hynn_fix_nis_count{instance="c:8000",model="ula-8"}'
        values: '0x40'
    promql_expr_test:
      - expr: model:hynn_frames:rate1m
        eval_time: 5m
        exp_samples:
          - labels: 'model:hynn_frames:rate1m{model="ula-8"}'
            value: 15
          - labels: 'model:hynn_frames:rate1m{model="ula-64"}'
            value: 1
      - expr: floor(model:hynn_locate_latency_seconds:p99_5m * 1000)
        eval_time: 6m
        exp_samples:
          - labels: '{model="ula-8"}'
            value: 19
          - labels: '{model="ula-64"}'
            value: 49
      - expr: model:hynn_fix_nis:mean5m
        eval_time: 6m
        exp_samples:
          - labels: 'model:hynn_fix_nis:mean5m{model="ula-8"}'
            value: 2
          - labels: 'model:hynn_fix_nis:mean5m{model="ula-64"}'
            value: 8
      - expr: round(model:hynn_fix_rejection:ratio5m * 1000)  # per mille
        eval_time: 6m
        exp_samples:
          - labels: '{model="ula-8"}'
            value: 91
          - labels: '{model="ula-64"}'
            value: 0

  # --- a replica down, replicas missing ----------------------------------------------------
  - interval: 15s
    input_series:
      - series: 'up{job="hynn-locator",instance="10.0.0.2:8000"}'
        values: '1 1 1 0x40'
      - series: 'up{job="hynn-locator",instance="10.0.0.3:8000"}'
        values: '1x43'
      - series: 'up{job="prometheus",instance="localhost:9090"}'
        values: '0x43'
    alert_rule_test:
      - eval_time: 2m
        alertname: HynnReplicaDown
        exp_alerts: []
      - eval_time: 4m
        alertname: HynnReplicaDown
        exp_alerts:
          - exp_labels:
              severity: page
              job: hynn-locator
              instance: 10.0.0.2:8000
            exp_annotations:
              summary: "locator replica 10.0.0.2:8000 does not answer /metrics"
              description: "Its scrapes have failed for 2 minutes: hung, overloaded, or stopped."
      - eval_time: 2m
        alertname: HynnReplicasMissing
        exp_alerts: []
      - eval_time: 4m
        alertname: HynnReplicasMissing
        exp_alerts:
          - exp_labels:
              severity: page
            exp_annotations:
              summary: "fewer than 2 locator replicas answer"
              description: "Fewer than 2 replicas have answered their scrapes for 2 minutes."

  - interval: 15s
    input_series:  # two replicas up: nothing fires
      - series: 'up{job="hynn-locator",instance="10.0.0.2:8000"}'
        values: '1x40'
      - series: 'up{job="hynn-locator",instance="10.0.0.3:8000"}'
        values: '1x40'
    alert_rule_test:
      - eval_time: 8m
        alertname: HynnReplicaDown
        exp_alerts: []
      - eval_time: 8m
        alertname: HynnReplicasMissing
        exp_alerts: []

  - interval: 15s
    input_series:  # no locator target at all (Docker's DNS names none)
      - series: 'up{job="prometheus",instance="localhost:9090"}'
        values: '1x40'
    alert_rule_test:
      - eval_time: 1m
        alertname: HynnReplicasMissing
        exp_alerts: []
      - eval_time: 3m
        alertname: HynnReplicasMissing
        exp_alerts:
          - exp_labels:
              severity: page
            exp_annotations:
              summary: "fewer than 2 locator replicas answer"
              description: "Fewer than 2 replicas have answered their scrapes for 2 minutes."

  # --- p99 over its target ---------------------------------------------------------------
  - interval: 15s
    input_series:  # ula-8 in (10, 20] ms, ula-64 in (20, 50] ms, from the start
      - series: 'hynn_http_request_duration_seconds_bucket{instance="a:8000",route="/locate",model="ula-8",le="0.02"}'
        values: '0+100x80'
      - series: 'hynn_http_request_duration_seconds_bucket{instance="a:8000",route="/locate",model="ula-8",le="+Inf"}'
        values: '0+100x80'
      - series: 'hynn_http_request_duration_seconds_bucket{instance="a:8000",route="/locate",model="ula-64",le="0.02"}'
        values: '0x80'
      - series: 'hynn_http_request_duration_seconds_bucket{instance="a:8000",route="/locate",model="ula-64",le="0.05"}'
        values: '0+100x80'
      - series: 'hynn_http_request_duration_seconds_bucket{instance="a:8000",route="/locate",model="ula-64",le="+Inf"}'
        values: '0+100x80'
    alert_rule_test:
      - eval_time: 8m
        alertname: HynnLocateLatencyHigh
        exp_alerts: []  # pending: not yet 10 minutes
      - eval_time: 15m
        alertname: HynnLocateLatencyHigh
        exp_alerts:
          - exp_labels:
              severity: ticket
              model: ula-64
            exp_annotations:
              summary: "p99 of /locate for ula-64 over its 20 ms target"
              description: "The server-side p99 of /locate is 49.7ms."

  # --- the session store unreachable -----------------------------------------------------
  - interval: 15s
    input_series:  # store failures from 5 to 10 min; refusals of other reasons throughout
      - series: 'hynn_refusals_total{instance="a:8000",reason="store_unavailable"}'
        values: '0x20 0+5x20 100x40'
      - series: 'hynn_refusals_total{instance="a:8000",reason="frame_rate"}'
        values: '0+50x80'
    alert_rule_test:
      - eval_time: 4m
        alertname: HynnSessionStoreUnavailable
        exp_alerts: []
      - eval_time: 8m
        alertname: HynnSessionStoreUnavailable
        exp_alerts:
          - exp_labels:
              severity: page
            exp_annotations:
              summary: "the session store (Redis) fails the locators' calls"
              description: "333.3m failed store calls a second: session routes answer 503."
      - eval_time: 15m
        alertname: HynnSessionStoreUnavailable
        exp_alerts: []

  # --- mean NIS leaving [0.5, 3] ---------------------------------------------------------
  - interval: 15s
    input_series:
      # ula-8 calibrated (mean 2), over two replicas and two versions.
      - series: 'hynn_fix_nis_sum{instance="a:8000",model="ula-8",version="v1"}'
        values: '0+20x80'
      - series: 'hynn_fix_nis_count{instance="a:8000",model="ula-8",version="v1"}'
        values: '0+10x80'
      - series: 'hynn_fix_nis_sum{instance="b:8000",model="ula-8",version="v2"}'
        values: '0+20x80'
      - series: 'hynn_fix_nis_count{instance="b:8000",model="ula-8",version="v2"}'
        values: '0+10x80'
      # ula-64 over-confident (mean 8), ula-32 under-confident (mean 0.3).
      - series: 'hynn_fix_nis_sum{instance="a:8000",model="ula-64"}'
        values: '0+80x80'
      - series: 'hynn_fix_nis_count{instance="a:8000",model="ula-64"}'
        values: '0+10x80'
      - series: 'hynn_fix_nis_sum{instance="a:8000",model="ula-32"}'
        values: '0+3x80'
      - series: 'hynn_fix_nis_count{instance="a:8000",model="ula-32"}'
        values: '0+10x80'
      # ula-16 mean 8 on 20 fixes in 5 min: too few to say.
      - series: 'hynn_fix_nis_sum{instance="a:8000",model="ula-16"}'
        values: '0+8x80'
      - series: 'hynn_fix_nis_count{instance="a:8000",model="ula-16"}'
        values: '0+1x80'
    alert_rule_test:
      - eval_time: 8m
        alertname: HynnModelNisDrift
        exp_alerts: []
      - eval_time: 16m
        alertname: HynnModelNisDrift
        exp_alerts:
          - exp_labels:
              severity: ticket
              model: ula-32
            exp_annotations:
              summary: "ula-32's mean NIS left [0.5, 3]"
              description: "Mean NIS 300m over 5 minutes, 2 or less while the model's stated errors hold."
          - exp_labels:
              severity: ticket
              model: ula-64
            exp_annotations:
              summary: "ula-64's mean NIS left [0.5, 3]"
              description: "Mean NIS 8 over 5 minutes, 2 or less while the model's stated errors hold."

  - interval: 15s
    input_series:  # drift that clears: mean 8 for 15 min, then 2
      - series: 'hynn_fix_nis_sum{instance="a:8000",model="ula-8"}'
        values: '0+80x60 4800+20x60'
      - series: 'hynn_fix_nis_count{instance="a:8000",model="ula-8"}'
        values: '0+10x120'
    alert_rule_test:
      - eval_time: 14m
        alertname: HynnModelNisDrift
        exp_alerts:
          - exp_labels:
              severity: ticket
              model: ula-8
            exp_annotations:
              summary: "ula-8's mean NIS left [0.5, 3]"
              description: "Mean NIS 8 over 5 minutes, 2 or less while the model's stated errors hold."
      - eval_time: 25m
        alertname: HynnModelNisDrift
        exp_alerts: []

  # --- the gate's rejection rate ---------------------------------------------------------
  - interval: 15s
    input_series:
      # ula-8 1 % (calibrated), ula-64 20 %, ula-16 none rejected (no counter yet), ula-32 a
      # filter without NIS rejecting (rejections only), ula-4 20 % of 25 fixes in 5 min.
      - series: 'hynn_fix_nis_count{instance="a:8000",model="ula-8"}'
        values: '0+99x80'
      - series: 'hynn_measurements_rejected_total{instance="a:8000",model="ula-8"}'
        values: '0+1x80'
      - series: 'hynn_fix_nis_count{instance="a:8000",model="ula-64"}'
        values: '0+80x80'
      - series: 'hynn_measurements_rejected_total{instance="b:8000",model="ula-64"}'
        values: '0+20x80'
      - series: 'hynn_fix_nis_count{instance="a:8000",model="ula-16"}'
        values: '0+100x80'
      - series: 'hynn_measurements_rejected_total{instance="a:8000",model="ula-32"}'
        values: '0+20x80'
      - series: 'hynn_fix_nis_count{instance="a:8000",model="ula-4"}'
        values: '0+0.8x80'
      - series: 'hynn_measurements_rejected_total{instance="a:8000",model="ula-4"}'
        values: '0+0.2x80'
    promql_expr_test:
      - expr: round(model:hynn_fix_rejection:ratio5m * 1000)  # per mille
        eval_time: 10m
        exp_samples:
          - labels: '{model="ula-8"}'
            value: 10
          - labels: '{model="ula-64"}'
            value: 200
          - labels: '{model="ula-16"}'
            value: 0
          - labels: '{model="ula-32"}'
            value: 1000
          - labels: '{model="ula-4"}'
            value: 200
    alert_rule_test:
      - eval_time: 8m
        alertname: HynnModelRejectionRateHigh
        exp_alerts: []
      - eval_time: 16m
        alertname: HynnModelRejectionRateHigh
        exp_alerts:
          - exp_labels:
              severity: ticket
              model: ula-32
            exp_annotations:
              summary: "the gate rejects 100% of ula-32's fixes"
              description: "Over 5 % of the fixes rejected for 10 minutes, about 1 % for a calibrated model."
          - exp_labels:
              severity: ticket
              model: ula-64
            exp_annotations:
              summary: "the gate rejects 20% of ula-64's fixes"
              description: "Over 5 % of the fixes rejected for 10 minutes, about 1 % for a calibrated model."
