# Only the gRPC (50051) and HTTP (8080) ports take connections, both TLS with access control. The
# image's Zenoh peer also listens (7447), with neither TLS nor authentication (zenoh is built with
# transport_tcp only) and every decision on it: this policy keeps it closed to the rest of the
# cluster. Share telemetry through a fleet router instead (EXOGATE_ZENOH_CONFIG with a client
# config, outbound; docs/OBSERVABILITY.md). Enforced where the cluster's network plugin supports
# NetworkPolicy.
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: exogate
  labels:
    app.kubernetes.io/name: exogate
spec:
  podSelector:
    matchLabels:
      app.kubernetes.io/name: exogate
  policyTypes:
    - Ingress
  ingress:
    - ports:
        - port: grpc
          protocol: TCP
        - port: http
          protocol: TCP
