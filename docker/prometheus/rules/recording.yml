# Per-model figures of the locator replicas, summed over replicas (and over any label but
# `model`, e.g. a bundle version). Names follow Prometheus's level:metric:operations.
groups:
  - name: hynn-model
    rules:
      # Frames located per second.
      - record: model:hynn_frames:rate1m
        expr: sum by (model) (rate(hynn_frames_total[1m]))

      # p99 of the server-side latency of one /locate request (stateless or a session's frame).
      - record: model:hynn_locate_latency_seconds:p99_5m
        expr: >
          histogram_quantile(0.99,
            sum by (model, le) (
              rate(hynn_http_request_duration_seconds_bucket{route="/locate", model!=""}[5m])))

      # Fixes through the Kalman gate: accepted by the tuned filter (each has a NIS) and
      # rejected. A counter appears at its first increment, so a missing one counts as 0.
      - record: model:hynn_fixes_accepted:rate5m
        expr: sum by (model) (rate(hynn_fix_nis_count[5m]))
      - record: model:hynn_fixes_rejected:rate5m
        expr: >
          sum by (model) (rate(hynn_measurements_rejected_total[5m]))
          or model:hynn_fixes_accepted:rate5m * 0

      - record: model:hynn_fixes_gated:rate5m
        expr: >
          model:hynn_fixes_rejected:rate5m
          + (model:hynn_fixes_accepted:rate5m or model:hynn_fixes_rejected:rate5m * 0)

      # The share of fixes the gate rejected (about 0.01 for a calibrated model: the gate is the
      # chi-square(2) 99 % quantile).
      - record: model:hynn_fix_rejection:ratio5m
        expr: model:hynn_fixes_rejected:rate5m / model:hynn_fixes_gated:rate5m

      # Mean normalised innovation squared of the accepted fixes (about 2 for a calibrated
      # model's 2-D fixes).
      - record: model:hynn_fix_nis:mean5m
        expr: >
          sum by (model) (rate(hynn_fix_nis_sum[5m]))
          / sum by (model) (rate(hynn_fix_nis_count[5m]))
