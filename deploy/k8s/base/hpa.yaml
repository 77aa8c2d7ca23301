# 2 to 10 replicas on CPU use (a CPU replica computes on its cores; saturated cores mean queued
# requests). Scale-down waits 5 minutes so a bursty fleet of robots does not flap the replicas.
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: geco-serve
  labels:
    app.kubernetes.io/name: geco-serve
    app.kubernetes.io/part-of: geco
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: geco-serve
  minReplicas: 2
  maxReplicas: 10
  metrics:
    - type: Resource
      resource:
        name: cpu
        target:
          type: Utilization
          averageUtilization: 70
  behavior:
    scaleUp:
      stabilizationWindowSeconds: 30
    scaleDown:
      stabilizationWindowSeconds: 300
