# Grafana datasource in the compose stack: deploy/grafana/provisioning/datasources/prometheus.yml
# with the prometheus service's address (same uid, so the dashboard's links keep working).
apiVersion: 1
datasources:
  - name: Prometheus
    uid: exogate-prometheus
    type: prometheus
    access: proxy
    url: http://prometheus:9090
    isDefault: true
