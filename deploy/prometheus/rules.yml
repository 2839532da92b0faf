# Recording and alerting rules for exogate. Check them with
#   promtool check rules deploy/prometheus/rules.yml
#   promtool test rules deploy/prometheus/rules_test.yml
groups:
  - name: exogate.recording
    rules:
      # OOD rate from the decision counters (the server also exports it directly, over its own
      # sliding minute, as exogate_ood_ratio).
      - record: exogate:ood_rate:ratio_rate1m
        expr: |
          sum by (job, instance, model, version) (rate(exogate_decisions_total{reason="out_of_distribution"}[1m]))
          /
          sum by (job, instance, model, version) (rate(exogate_decisions_total{reason=~"in_distribution|out_of_distribution|hold"}[1m]))
      - record: exogate:decisions:rate1m
        expr: sum by (job, instance, model, version, outcome) (rate(exogate_decisions_total[1m]))
      - record: exogate:decision_latency_seconds:p50_1m
        expr: histogram_quantile(0.50, sum by (job, instance, model, version, le) (rate(exogate_decision_latency_seconds_bucket[1m])))
      - record: exogate:decision_latency_seconds:p99_1m
        expr: histogram_quantile(0.99, sum by (job, instance, model, version, le) (rate(exogate_decision_latency_seconds_bucket[1m])))
      - record: exogate:inference_duration_seconds:p99_1m
        expr: histogram_quantile(0.99, sum by (job, instance, model, version, le) (rate(exogate_inference_duration_seconds_bucket[1m])))

  - name: exogate.alerts
    rules:
      - alert: ExogateOodRateSpike
        # More than a fifth of the judged windows out of distribution over a minute, sustained.
        expr: exogate_ood_ratio > 0.2
        for: 1m
        labels:
          severity: warning
        annotations:
          summary: "OOD rate {{ $value | humanizePercentage }} on {{ $labels.model }} v{{ $labels.version }} ({{ $labels.instance }})"
          description: "Users are walking outside the training distribution (new activity, terrain or a sensor problem); the exoskeletons are disengaging."
      - alert: ExogateDecisionLatencyOverControlPeriod
        # p99 window-complete-to-decision above one control period (5.7 ms at 175 Hz).
        expr: exogate:decision_latency_seconds:p99_1m > 0.0057
        for: 2m
        labels:
          severity: critical
        annotations:
          summary: "p99 decision latency {{ $value | humanizeDuration }} on {{ $labels.model }} v{{ $labels.version }} ({{ $labels.instance }})"
          description: "Decisions take longer than one control period; deadlines will disengage the gate."
      - alert: ExogateTelemetryDrops
        expr: increase(exogate_telemetry_dropped_total[5m]) > 0
        labels:
          severity: warning
        annotations:
          summary: "{{ $labels.instance }} dropped {{ $value }} telemetry events in 5 min"
          description: "The Zenoh/dashboard telemetry queue overflowed; subscribers miss decisions (the gate itself is unaffected)."
      - alert: ExogateNoModelLoaded
        expr: up{job="exogate"} == 1 unless on (job, instance) (exogate_models_loaded == 1)
        for: 1m
        labels:
          severity: critical
        annotations:
          summary: "{{ $labels.instance }} serves no model"
          description: "Every bundle was refused or the repository is empty; the server is not ready and every stream fails."
      - alert: ExogateDown
        expr: up{job="exogate"} == 0
        for: 1m
        labels:
          severity: critical
        annotations:
          summary: "{{ $labels.instance }} cannot be scraped"
