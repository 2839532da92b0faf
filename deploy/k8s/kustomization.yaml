# kubectl apply -k deploy/k8s   (after creating the Secrets exogate-admin-token, exogate-tls and
# exogate-devices-ca: docs/DEPLOY.md, secret.example.yaml; they are never part of this list)
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: exogate
resources:
  - namespace.yaml
  - configmap.yaml
  - statefulset.yaml
  - service.yaml
  - service-headless.yaml
  - poddisruptionbudget.yaml
  - networkpolicy.yaml
# Point at your registry: kustomize edit set image exogate=registry.example.com/exogate:0.1.0
images:
  - name: exogate
    newName: localhost/exogate
    newTag: latest
