# Unit tests of rules.yml: promtool test rules deploy/prometheus/rules_test.yml
rule_files:
  - rules.yml
evaluation_interval: 15s
tests:
  - interval: 15s
    input_series:
      - series: 'exogate_ood_ratio{job="exogate", instance="a:8080", model="m", version="1"}'
        values: "0.05 0.05 0.5 0.5 0.5 0.5 0.5 0.5 0.5 0.5"
      - series: 'up{job="exogate", instance="a:8080"}'
        values: "1x10"
      - series: 'exogate_models_loaded{job="exogate", instance="a:8080", model="m", version="1", architecture="lof"}'
        values: "1x10"
      - series: 'up{job="exogate", instance="b:8080"}'
        values: "1x10"
      - series: 'exogate_telemetry_dropped_total{job="exogate", instance="a:8080"}'
        values: "0 0 0 0 5 5 5 5 5 5"
      - series: 'exogate_decisions_total{job="exogate", instance="a:8080", model="m", version="1", role="primary", outcome="assist", reason="in_distribution"}'
        values: "0+30x10"
      - series: 'exogate_decisions_total{job="exogate", instance="a:8080", model="m", version="1", role="primary", outcome="disengage", reason="out_of_distribution"}'
        values: "0+10x10"
      - series: 'exogate_decisions_total{job="exogate", instance="a:8080", model="m", version="1", role="primary", outcome="disengage", reason="warm_up"}'
        values: "0+100x10"
    promql_expr_test:
      - expr: exogate:ood_rate:ratio_rate1m
        eval_time: 2m
        exp_samples:
          - labels: 'exogate:ood_rate:ratio_rate1m{job="exogate", instance="a:8080", model="m", version="1"}'
            value: 0.25
    alert_rule_test:
      - eval_time: 30s
        alertname: ExogateOodRateSpike
        exp_alerts: []
      - eval_time: 2m
        alertname: ExogateOodRateSpike
        exp_alerts:
          - exp_labels:
              severity: warning
              job: exogate
              instance: "a:8080"
              model: m
              version: "1"
            exp_annotations:
              summary: "OOD rate 50% on m v1 (a:8080)"
              description: "Users are walking outside the training distribution (new activity, terrain or a sensor problem); the exoskeletons are disengaging."
      - eval_time: 2m
        alertname: ExogateNoModelLoaded
        exp_alerts:
          - exp_labels:
              severity: critical
              job: exogate
              instance: "b:8080"
            exp_annotations:
              summary: "b:8080 serves no model"
              description: "Every bundle was refused or the repository is empty; the server is not ready and every stream fails."
      - eval_time: 1m30s
        alertname: ExogateTelemetryDrops
        exp_alerts:
          - exp_labels:
              severity: warning
              job: exogate
              instance: "a:8080"
            exp_annotations:
              summary: "a:8080 dropped 5 telemetry events in 5 min"
              description: "The Zenoh/dashboard telemetry queue overflowed; subscribers miss decisions (the gate itself is unaffected)."
