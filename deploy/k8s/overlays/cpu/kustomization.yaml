# CPU replicas: `kubectl apply -k deploy/k8s/overlays/cpu`. Two torch threads on two cores
# per pod; the HPA of the base scales on CPU use.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - ../../base
images:
  - name: geco-serve
    newTag: 0.1.0
patches:
  - path: deployment.yaml
  - path: configmap.yaml
