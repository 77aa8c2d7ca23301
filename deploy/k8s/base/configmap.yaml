# Server settings, as the GECO_* environment variables every `geco serve` flag reads
# (`geco serve --help`). The image already sets GECO_HOST=0.0.0.0 and the model repository.
# A change here reaches the pods at their next restart: `kubectl rollout restart deploy/geco-serve`.
apiVersion: v1
kind: ConfigMap
metadata:
  name: geco-serve-config
  labels:
    app.kubernetes.io/name: geco-serve
    app.kubernetes.io/part-of: geco
data:
  GECO_HOST: "0.0.0.0"
  GECO_HTTP_PORT: "8000"
  GECO_GRPC_PORT: "8001"
  GECO_DEVICE: cpu
  GECO_THREADS: "1"
  GECO_BATCHING: iteration
  GECO_MAX_BATCH_SIZE: "32"
  GECO_MAX_QUEUE_SIZE: "256"
  # On SIGTERM: first 5 s unready but still serving (the lame duck: the pod leaves the
  # Service's endpoints, and any balancer that only health-checks sees /readyz 503 and gRPC
  # health NOT_SERVING), then the drain, 30 s at most for in-flight requests. Keep
  # terminationGracePeriodSeconds (deployment.yaml) at the two + 5 s.
  GECO_LAME_DUCK_S: "5"
  GECO_SHUTDOWN_GRACE_S: "30"
  GECO_LOG_FORMAT: json
  GECO_LOG_LEVEL: info
  # The Secret geco-serve-api-keys, mounted by deployment.yaml; one key per line.
  GECO_API_KEY_FILE: /etc/geco/api-keys/keys
