# Prometheus in the compose stack (deploy/compose/compose.yaml): deploy/prometheus/prometheus.yml
# with the exogate service as target. The compose file mounts this file and
# deploy/prometheus/rules.yml side by side in /etc/prometheus/.
global:
  scrape_interval: 5s
  evaluation_interval: 5s

rule_files:
  - rules.yml

scrape_configs:
  - job_name: exogate
    metrics_path: /metrics
    # exogate serves /metrics over TLS and only with the admin token (EXOGATE_PROTECT_READ); both
    # files are compose secrets of the prometheus service. The server has one token for reads
    # and writes: this container holds it too.
    scheme: https
    authorization:
      type: Bearer
      credentials_file: /run/secrets/admin-token
    tls_config:
      ca_file: /run/secrets/server-ca
    static_configs:
      # `server_id` matches the service's EXOGATE_SERVER_ID (Zenoh keys exogate/compose/...).
      - targets: ["exogate:8080"]
        labels:
          server_id: compose
