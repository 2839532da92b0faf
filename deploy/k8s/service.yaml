apiVersion: v1
kind: Service
metadata:
  name: exogate
  labels:
    app.kubernetes.io/name: exogate
spec:
  type: ClusterIP
  selector:
    app.kubernetes.io/name: exogate
  ports:
    # Both ports speak TLS (the pod terminates it). The devices' mTLS identity only reaches the
    # server if nothing in front terminates TLS: route gRPC through an L4 / TLS-passthrough proxy,
    # never an HTTP/2 proxy that re-originates the connection.
    - name: grpc
      port: 50051
      targetPort: grpc
      protocol: TCP
    - name: http
      port: 8080
      targetPort: http
      protocol: TCP
      appProtocol: https
