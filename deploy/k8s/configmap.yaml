# The routing config (--routing / EXOGATE_ROUTING), mounted as /etc/exogate/routing/routing.toml.
# The mount is a directory (no subPath), so an edited ConfigMap reaches the pod (within the
# kubelet's sync period); then reload it: POST /v1/routing/reload (HTTPS) with the admin token
# (docs/DEPLOY.md, "Kubernetes").
apiVersion: v1
kind: ConfigMap
metadata:
  name: exogate-routing
  labels:
    app.kubernetes.io/name: exogate
data:
  routing.toml: |
    # Open.model may name a group: the device is assigned to one primary arm by a stable hash of
    # its device id (sticky: the same device always gets the same arm while the weights hold).
    [groups.gait]
    primaries = [ { model = "ensemble-gait-phase", weight = 90 }, { model = "ensemble-synthetic", weight = 10 } ]
    # Shadow models score the same windows (every 25 samples); they never gate.
    shadows = [ { model = "ae-lof", hop = 25 }, { model = "gan", hop = 25 } ]

    # Which versions on disk are served (versions = { latest = N } | [1, 3] | "all"), and the
    # default one (otherwise the highest loaded).
    [models.ensemble-gait-phase]
    versions = { latest = 2 }
