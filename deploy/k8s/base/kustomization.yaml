# GeCO Serve on Kubernetes: `kubectl apply -k deploy/k8s/overlays/cpu` (or overlays/gpu).
# The base alone is the CPU deployment with the image tag `geco-serve:0.1.0`.
# Needs: a Secret geco-serve-api-keys (README.md, "Operations"); for servicemonitor.yaml and
# prometheusrule.yaml the Prometheus Operator's CRDs (drop both from this list without it).
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - configmap.yaml
  - deployment.yaml
  - service.yaml
  - hpa.yaml
  - pdb.yaml
  - servicemonitor.yaml
  - prometheusrule.yaml
