apiVersion: v1
kind: ConfigMap
metadata:
  name: geco-serve-config
data:
  GECO_THREADS: "2"
