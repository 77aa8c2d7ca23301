# The CPU deployment on one machine, no cluster: podman's `kube play` runs it as a real pod
# from the local image (`make image`). tests/deploy/test_kube_play.py brings it up and down.
#
#   kubectl kustomize deploy/k8s/overlays/podman > geco-serve.yaml
#   podman secret create geco-serve-api-keys secret.yaml   # a Kubernetes Secret manifest with
#                                                          # data.keys (podman >= 4.4 also
#                                                          # takes it as `podman kube play`)
#   podman kube play geco-serve.yaml      # HTTP + WebSocket on 127.0.0.1:8000, gRPC on :8001
#   podman pod stop -t 40 geco-serve-pod-0   # SIGTERM: lame duck, drain, exit 0 (the grace
#                                            # period; podman 4.3's kube down alone SIGKILLs)
#   podman kube down geco-serve.yaml      # removes the pod
#
# kube play runs the Deployment (one pod), the ConfigMap its envFrom names and the Secret its
# volume names. It has no Service, HorizontalPodAutoscaler, PodDisruptionBudget,
# ServiceMonitor or PrometheusRule: it skips them (they stay schema-validated,
# tests/deploy/test_kubernetes.py). Nor does it run HTTP or gRPC probes itself: podman turns
# a liveness probe into its health check (`podman healthcheck run`), which runs the command
# inside the container, so liveness here is an exec of the image's Python; readiness and
# startup are the base's, checked by the test from outside.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - ../cpu
patches:
  - path: deployment.yaml
