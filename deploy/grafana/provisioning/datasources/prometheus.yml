# Grafana datasource provisioning: the fleet's Prometheus (deploy/prometheus/prometheus.yml).
apiVersion: 1
datasources:
  - name: Prometheus
    uid: exogate-prometheus
    type: prometheus
    access: proxy
    url: http://127.0.0.1:9090
    isDefault: true
