# The fleet's per-box addresses: a headless Service (no virtual IP, no load balancing) gives each
# ready StatefulSet pod its own DNS name,
#   exogate-<i>.exogate-headless.exogate.svc.cluster.local
# and the devices are given that list (docs/DEPLOY.md, "Multi-box fleet"). A box that is not
# ready (models not loaded yet, draining) has no address: devices fail over from it. The
# ClusterIP Service `exogate` (service.yaml) stays for the HTTP API and single-endpoint clients.
# The server certificate must name these hosts (*.exogate-headless.exogate.svc and
# *.exogate-headless.exogate.svc.cluster.local; secret.example.yaml).
apiVersion: v1
kind: Service
metadata:
  name: exogate-headless
  labels:
    app.kubernetes.io/name: exogate
spec:
  clusterIP: None
  # Only ready boxes get a name.
  publishNotReadyAddresses: false
  selector:
    app.kubernetes.io/name: exogate
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
      protocol: TCP
    - name: http
      port: 8080
      targetPort: http
      protocol: TCP
      appProtocol: https
