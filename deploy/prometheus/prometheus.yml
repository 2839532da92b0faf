# Prometheus scrape configuration for an exogate fleet. Every server (box) exposes /metrics on its
# HTTP port (default 127.0.0.1:8080; bind it to an address Prometheus can reach) and is one target
# of the `exogate` job: the alert rules fire per box (instance) and fleet-wide (rules.yml,
# exogate.fleet.*). List every box here, each with its --server-id (its Zenoh keys,
# exogate/<server-id>/...); on Kubernetes use kubernetes.yml (pod discovery) instead. The
# addresses below are three boxes on one machine (HTTP ports 8080-8082): replace them with the
# boxes' addresses. Check it with
#   promtool check config deploy/prometheus/prometheus.yml
global:
  scrape_interval: 5s
  evaluation_interval: 5s

rule_files:
  - rules.yml

scrape_configs:
  - job_name: exogate
    metrics_path: /metrics
    static_configs:
      - targets: ["127.0.0.1:8080"]
        labels:
          server_id: exogate-0
      - targets: ["127.0.0.1:8081"]
        labels:
          server_id: exogate-1
      - targets: ["127.0.0.1:8082"]
        labels:
          server_id: exogate-2
