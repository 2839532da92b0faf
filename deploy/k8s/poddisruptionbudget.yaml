# Voluntary disruptions (node drains, cluster upgrades) take one box at a time: its devices fail
# over to the others (a gap and a fresh warm-up each), and the fleet never loses two boxes to
# maintenance at once. Involuntary ones (a node dies) are what the clients' failover is for.
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: exogate
  labels:
    app.kubernetes.io/name: exogate
spec:
  maxUnavailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: exogate
