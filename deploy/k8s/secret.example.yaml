# EXAMPLE ONLY: the three Secrets the StatefulSet mounts, with placeholder values. They are not in
# kustomization.yaml, and a real token or key must never be committed. Create the real ones with
# kubectl from files (docs/DEPLOY.md, "Kubernetes"):
#
#   (umask 077; openssl rand -hex 32 > admin-token)
#   kubectl -n exogate create secret generic exogate-admin-token --from-file=admin-token=./admin-token
#   kubectl -n exogate create secret tls exogate-tls --cert=server.crt --key=server.key
#   kubectl -n exogate create secret generic exogate-devices-ca --from-file=ca.crt=./devices-ca.crt
#
# server.crt must name what clients connect to (subjectAltName: the Service's DNS names
# exogate.exogate.svc and exogate.exogate.svc.cluster.local; every box's own name,
# *.exogate-headless.exogate.svc and *.exogate-headless.exogate.svc.cluster.local, which the
# devices of a multi-box fleet connect to; and any other name or address the devices use); devices-ca.crt is the CA that signed the devices' client certificates (CN or SAN = the
# device id). cert-manager can keep exogate-tls current instead (restart the pod after a renewal).
# Applying this file as it is gives a pod that refuses to start (the placeholders are not PEM).
apiVersion: v1
kind: Secret
metadata:
  name: exogate-admin-token
  namespace: exogate
type: Opaque
stringData:
  admin-token: REPLACE-WITH-THE-OUTPUT-OF-openssl-rand-hex-32
---
apiVersion: v1
kind: Secret
metadata:
  name: exogate-tls
  namespace: exogate
type: kubernetes.io/tls
stringData:
  tls.crt: REPLACE-WITH-THE-SERVER-CERTIFICATE-CHAIN-PEM
  tls.key: REPLACE-WITH-THE-SERVER-PRIVATE-KEY-PEM
---
apiVersion: v1
kind: Secret
metadata:
  name: exogate-devices-ca
  namespace: exogate
type: Opaque
stringData:
  ca.crt: REPLACE-WITH-THE-CA-BUNDLE-PEM-THAT-SIGNED-THE-DEVICE-CERTIFICATES
