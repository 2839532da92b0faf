# Prometheus scrape configuration for the Kubernetes deployment (deploy/k8s). The pods serve
# /metrics over TLS and only with the admin token (EXOGATE_PROTECT_READ), so the scrape needs:
#   - the admin token in a file: a copy of the Secret exogate-admin-token in Prometheus' own
#     namespace (Secrets are namespaced), mounted read-only at /etc/prometheus/secrets/exogate-admin-token/;
#     the server has one token for reads and writes, so guard this copy like the original;
#   - the CA that signed the server certificate (the exogate-tls Secret's issuer), mounted at
#     /etc/prometheus/secrets/exogate-server-ca/ca.crt; pods are scraped by IP, so the name checked
#     in the certificate is the Service's, which the certificate must list (server_name below).
# With the Prometheus Operator, a PodMonitor says the same: authorization.credentials (Secret key),
# tlsConfig.ca.secret and tlsConfig.serverName. Check it with
#   promtool check config deploy/prometheus/kubernetes.yml
global:
  scrape_interval: 5s
  evaluation_interval: 5s

rule_files:
  - rules.yml

scrape_configs:
  - job_name: exogate
    metrics_path: /metrics
    scheme: https
    authorization:
      type: Bearer
      credentials_file: /etc/prometheus/secrets/exogate-admin-token/admin-token
    tls_config:
      ca_file: /etc/prometheus/secrets/exogate-server-ca/ca.crt
      server_name: exogate.exogate.svc
    kubernetes_sd_configs:
      - role: pod
        namespaces:
          names: [exogate]
    relabel_configs:
      # The pods that ask for it (prometheus.io/scrape), on their http port only.
      - source_labels: [__meta_kubernetes_pod_annotation_prometheus_io_scrape]
        action: keep
        regex: "true"
      - source_labels: [__meta_kubernetes_pod_container_port_name]
        action: keep
        regex: http
      # `server_id`: the pod name, which is the server's EXOGATE_SERVER_ID (Zenoh keys).
      - source_labels: [__meta_kubernetes_pod_name]
        target_label: server_id
