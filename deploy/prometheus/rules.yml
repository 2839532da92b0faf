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

  # A multi-box fleet (docs/DEPLOY.md, "Multi-box fleet"): every box is one target of the job
  # (static targets or Kubernetes pod discovery); these add up across the boxes.
  - name: exogate.fleet.recording
    rules:
      # Boxes that answer the scrape.
      - record: exogate:fleet_boxes_up:sum
        expr: sum by (job) (up{job="exogate"})
      - record: exogate:fleet_boxes:count
        expr: count by (job) (up{job="exogate"})
      # The fleet's OOD rate among judged windows, over every box, per model.
      - record: exogate:fleet_ood_rate:ratio_rate5m
        expr: |
          sum by (job, model) (rate(exogate_decisions_total{role="primary", reason="out_of_distribution"}[5m]))
          /
          sum by (job, model) (rate(exogate_decisions_total{role="primary", reason=~"in_distribution|out_of_distribution|hold"}[5m]))
      # The share of the devices' decisions that disengage, over every box (warm-ups after a
      # failover count: the wearers are without assistance then).
      - record: exogate:fleet_disengage_rate:ratio_rate5m
        expr: |
          sum by (job) (rate(exogate_decisions_total{role="primary", outcome="disengage"}[5m]))
          /
          sum by (job) (rate(exogate_decisions_total{role="primary"}[5m]))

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

  - name: exogate.fleet.alerts
    rules:
      - alert: ExogateBoxDownFleetServing
        # One box down while others answer: its devices have failed over to the others (a gap
        # and a fresh warm-up each) and the fleet runs without that box's headroom.
        expr: |
          up{job="exogate"} == 0
          and on (job) (exogate:fleet_boxes_up:sum > 0)
        for: 1m
        labels:
          severity: warning
        annotations:
          summary: "box {{ $labels.instance }} is down; its devices failed over to the other boxes"
          description: "Bring the box back (or replace it) before another one goes: the remaining boxes carry its devices."
      - alert: ExogateFleetDown
        # No box answers: every device is disengaged.
        expr: exogate:fleet_boxes_up:sum == 0
        for: 1m
        labels:
          severity: critical
        annotations:
          summary: "no box of the {{ $labels.job }} fleet can be scraped"
          description: "Every gate server is down or unreachable; every exoskeleton is disengaged."
      - alert: ExogateFleetOodRateHigh
        # More than a fifth of the judged windows out of distribution across the whole fleet,
        # for 5 min: not one box or one device but the population (a new activity, terrain, a
        # sensor batch, or a model that does not fit the wearers).
        expr: exogate:fleet_ood_rate:ratio_rate5m > 0.2
        for: 5m
        labels:
          severity: warning
        annotations:
          summary: "fleet-wide OOD rate {{ $value | humanizePercentage }} on {{ $labels.model }}"
          description: "Across every box, the devices are walking outside the training distribution; the exoskeletons are disengaging."
      - alert: ExogateFleetDisengageRateHigh
        # More than half of all decisions disengage across the fleet for 10 min.
        expr: exogate:fleet_disengage_rate:ratio_rate5m > 0.5
        for: 10m
        labels:
          severity: warning
        annotations:
          summary: "fleet-wide disengage rate {{ $value | humanizePercentage }}"
          description: "Most decisions on every box disengage (OOD, faults, warm-ups after failovers): the wearers are mostly without assistance."
      - alert: ExogateFleetModelVersionsDiffer
        # A model version loaded on some boxes that answer but not on all of them: a device
        # failing over to another box would be refused or run another version.
        expr: |
          count by (job, model, version) (exogate_models_loaded == 1)
          < on (job) group_left ()
          count by (job) (up{job="exogate"} == 1)
        for: 5m
        labels:
          severity: warning
        annotations:
          summary: "{{ $labels.model }} v{{ $labels.version }} is loaded on only {{ $value }} of the boxes that are up"
          description: "The boxes disagree on the model versions they serve; check with deploy/check-fleet-models.py and align the repositories."
