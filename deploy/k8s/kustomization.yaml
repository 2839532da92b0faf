# kubectl apply -k deploy/k8s   (after creating the admin token Secret, docs/DEPLOY.md)
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: exogate
resources:
  - namespace.yaml
  - configmap.yaml
  - deployment.yaml
  - service.yaml
# Point at your registry: kustomize edit set image exogate=registry.example.com/exogate:0.1.0
images:
  - name: exogate
    newName: localhost/exogate
    newTag: latest
