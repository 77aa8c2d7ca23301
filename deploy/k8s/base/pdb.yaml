# Voluntary disruptions (node drains, upgrades) take one replica at a time; each drains first.
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: geco-serve
  labels:
    app.kubernetes.io/name: geco-serve
    app.kubernetes.io/part-of: geco
spec:
  maxUnavailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: geco-serve
