# The admin token Secret the Deployment mounts (not in kustomization.yaml: never commit a token).
# Prefer: kubectl -n exogate create secret generic exogate-admin-token --from-file=admin-token=./admin-token
apiVersion: v1
kind: Secret
metadata:
  name: exogate-admin-token
  namespace: exogate
type: Opaque
stringData:
  admin-token: REPLACE-WITH-THE-OUTPUT-OF-openssl-rand-hex-32
