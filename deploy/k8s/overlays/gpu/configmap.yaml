apiVersion: v1
kind: ConfigMap
metadata:
  name: geco-serve-config
data:
  GECO_DEVICE: cuda
  GECO_THREADS: "2"
  GECO_MAX_BATCH_SIZE: "128"
  GECO_MAX_QUEUE_SIZE: "512"
