# Grafana dashboard provisioning: loads deploy/grafana/dashboards/*.json (mount or copy that
# folder to the path below).
apiVersion: 1
providers:
  - name: exogate
    folder: exogate
    type: file
    disableDeletion: true
    updateIntervalSeconds: 30
    options:
      path: /var/lib/grafana/dashboards/exogate
