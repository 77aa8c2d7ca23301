# GPU replicas hardly load their CPUs: scale on the scheduler queue instead, the
# geco_queue_depth gauge served to the HPA as a Pods metric by prometheus-adapter (README.md,
# "Operations"). CPU stays as a second signal; the HPA follows whichever asks for more.
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: geco-serve
spec:
  minReplicas: 1
  maxReplicas: 4
  metrics:
    - type: Pods
      pods:
        metric:
          name: geco_queue_depth
        target:
          type: AverageValue
          averageValue: "16"
    - type: Resource
      resource:
        name: cpu
        target:
          type: Utilization
          averageUtilization: 80
