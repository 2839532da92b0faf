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
    - name: grpc
      port: 50051
      targetPort: grpc
      protocol: TCP
      appProtocol: kubernetes.io/h2c
    - name: http
      port: 8080
      targetPort: http
      protocol: TCP
      appProtocol: http
