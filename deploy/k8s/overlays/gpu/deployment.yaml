apiVersion: apps/v1
kind: Deployment
metadata:
  name: geco-serve
spec:
  replicas: 1
  template:
    spec:
      tolerations:
        - key: nvidia.com/gpu
          operator: Exists
          effect: NoSchedule
      containers:
        - name: geco-serve
          # CUDA initialisation and the warm-up take longer than on the CPU.
          startupProbe:
            grpc:
              port: 8001
            periodSeconds: 2
            failureThreshold: 180
          resources:
            requests:
              cpu: "2"
              memory: 4Gi
              nvidia.com/gpu: 1
            limits:
              cpu: "4"
              memory: 8Gi
              nvidia.com/gpu: 1
