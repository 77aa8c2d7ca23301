apiVersion: apps/v1
kind: Deployment
metadata:
  name: geco-serve
spec:
  template:
    spec:
      containers:
        - name: geco-serve
          resources:
            requests:
              cpu: "2"
              memory: 1Gi
            limits:
              cpu: "2"
              memory: 2Gi
