# Prometheus scrape configuration for an exogate fleet. Every server exposes /metrics on its HTTP
# port (default 127.0.0.1:8080; bind it to an address Prometheus can reach). Check it with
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
      # One target per exogate server; `server_id` should match its --server-id (Zenoh keys).
      - targets: ["127.0.0.1:8080"]
        labels:
          server_id: exogate
