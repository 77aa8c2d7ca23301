# One NVIDIA GPU per replica: `kubectl apply -k deploy/k8s/overlays/gpu`. Needs the NVIDIA
# device plugin (the nvidia.com/gpu resource) and the image built with --build-arg VARIANT=cuda.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - ../../base
images:
  - name: geco-serve
    newTag: 0.1.0-cuda
patches:
  - path: deployment.yaml
  - path: configmap.yaml
  - path: hpa.yaml
