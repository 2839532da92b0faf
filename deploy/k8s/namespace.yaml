apiVersion: v1
kind: Namespace
metadata:
  name: exogate
  labels:
    app.kubernetes.io/part-of: exogate
    # The pod fits the "restricted" Pod Security Standard.
    pod-security.kubernetes.io/enforce: restricted
