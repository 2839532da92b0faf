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

  # A fleet of three boxes: b dies at 2m while a and c stay up; at 6m every box is down.
  - interval: 1m
    input_series:
      - series: 'up{job="exogate", instance="a:8080"}'
        values: "1 1 1 1 1 1 0 0 0 0"
      - series: 'up{job="exogate", instance="b:8080"}'
        values: "1 1 0 0 0 0 0 0 0 0"
      - series: 'up{job="exogate", instance="c:8080"}'
        values: "1 1 1 1 1 1 0 0 0 0"
    promql_expr_test:
      - expr: exogate:fleet_boxes_up:sum
        eval_time: 3m
        exp_samples:
          - labels: 'exogate:fleet_boxes_up:sum{job="exogate"}'
            value: 2
    alert_rule_test:
      - eval_time: 2m
        alertname: ExogateBoxDownFleetServing
        exp_alerts: []
      - eval_time: 3m
        alertname: ExogateBoxDownFleetServing
        exp_alerts:
          - exp_labels:
              severity: warning
              job: exogate
              instance: "b:8080"
            exp_annotations:
              summary: "box b:8080 is down; its devices failed over to the other boxes"
              description: "Bring the box back (or replace it) before another one goes: the remaining boxes carry its devices."
      - eval_time: 3m
        alertname: ExogateFleetDown
        exp_alerts: []
      # Every box down: the fleet alert, and no longer "the others serve".
      - eval_time: 8m
        alertname: ExogateBoxDownFleetServing
        exp_alerts: []
      - eval_time: 8m
        alertname: ExogateFleetDown
        exp_alerts:
          - exp_labels:
              severity: critical
              job: exogate
            exp_annotations:
              summary: "no box of the exogate fleet can be scraped"
              description: "Every gate server is down or unreachable; every exoskeleton is disengaged."

  # Fleet-wide rates: box a is fine (10% OOD), box b sees 60% OOD: the fleet is at 35% OOD and
  # 74% disengaged (b's warm-ups count). b loads v2 of the model, which a does not.
  - interval: 1m
    input_series:
      - series: 'up{job="exogate", instance="a:8080"}'
        values: "1x20"
      - series: 'up{job="exogate", instance="b:8080"}'
        values: "1x20"
      - series: 'exogate_models_loaded{job="exogate", instance="a:8080", model="m", version="1", architecture="lof"}'
        values: "1x20"
      - series: 'exogate_models_loaded{job="exogate", instance="b:8080", model="m", version="1", architecture="lof"}'
        values: "1x20"
      - series: 'exogate_models_loaded{job="exogate", instance="b:8080", model="m", version="2", architecture="lof"}'
        values: "1x20"
      - series: 'exogate_decisions_total{job="exogate", instance="a:8080", model="m", version="1", role="primary", outcome="assist", reason="in_distribution"}'
        values: "0+540x20"
      - series: 'exogate_decisions_total{job="exogate", instance="a:8080", model="m", version="1", role="primary", outcome="disengage", reason="out_of_distribution"}'
        values: "0+60x20"
      - series: 'exogate_decisions_total{job="exogate", instance="b:8080", model="m", version="1", role="primary", outcome="assist", reason="in_distribution"}'
        values: "0+240x20"
      - series: 'exogate_decisions_total{job="exogate", instance="b:8080", model="m", version="1", role="primary", outcome="disengage", reason="out_of_distribution"}'
        values: "0+360x20"
      - series: 'exogate_decisions_total{job="exogate", instance="b:8080", model="m", version="1", role="primary", outcome="disengage", reason="warm_up"}'
        values: "0+1800x20"
      # Shadow decisions are not what the devices get: left out of the fleet rates.
      - series: 'exogate_decisions_total{job="exogate", instance="a:8080", model="m", version="2", role="shadow", outcome="disengage", reason="out_of_distribution"}'
        values: "0+6000x20"
    promql_expr_test:
      - expr: exogate:fleet_ood_rate:ratio_rate5m
        eval_time: 10m
        exp_samples:
          - labels: 'exogate:fleet_ood_rate:ratio_rate5m{job="exogate", model="m"}'
            value: 0.35
      - expr: exogate:fleet_disengage_rate:ratio_rate5m
        eval_time: 10m
        exp_samples:
          - labels: 'exogate:fleet_disengage_rate:ratio_rate5m{job="exogate"}'
            value: 0.74
    alert_rule_test:
      - eval_time: 4m
        alertname: ExogateFleetOodRateHigh
        exp_alerts: []
      - eval_time: 12m
        alertname: ExogateFleetOodRateHigh
        exp_alerts:
          - exp_labels:
              severity: warning
              job: exogate
              model: m
            exp_annotations:
              summary: "fleet-wide OOD rate 35% on m"
              description: "Across every box, the devices are walking outside the training distribution; the exoskeletons are disengaging."
      - eval_time: 8m
        alertname: ExogateFleetDisengageRateHigh
        exp_alerts: []
      - eval_time: 17m
        alertname: ExogateFleetDisengageRateHigh
        exp_alerts:
          - exp_labels:
              severity: warning
              job: exogate
            exp_annotations:
              summary: "fleet-wide disengage rate 74%"
              description: "Most decisions on every box disengage (OOD, faults, warm-ups after failovers): the wearers are mostly without assistance."
      - eval_time: 10m
        alertname: ExogateFleetModelVersionsDiffer
        exp_alerts:
          - exp_labels:
              severity: warning
              job: exogate
              model: m
              version: "2"
            exp_annotations:
              summary: "m v2 is loaded on only 1 of the boxes that are up"
              description: "The boxes disagree on the model versions they serve; check with deploy/check-fleet-models.py and align the repositories."
