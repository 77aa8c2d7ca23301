apiVersion: apps/v1
kind: Deployment
metadata:
  name: geco-serve
spec:
  replicas: 1  # the host ports below can be bound once
  template:
    spec:
      containers:
        - name: geco-serve
          ports:
            - name: http
              containerPort: 8000
              protocol: TCP
              hostIP: 127.0.0.1
              hostPort: 8000
            - name: grpc
              containerPort: 8001
              protocol: TCP
              hostIP: 127.0.0.1
              hostPort: 8001
          # podman runs an httpGet probe with curl inside the container, which the image has
          # not: the same GET /healthz by the image's health check script. (podman 4.3 joins
          # the command's words with spaces into a shell line: no quoting survives.)
          livenessProbe:
            httpGet: null
            exec:
              command: ["python", "/usr/local/lib/geco/healthcheck.py", "/healthz"]
      volumes:
        - name: api-keys
          secret:
            secretName: geco-serve-api-keys
            # podman 4.3 reads this field unconditionally (it crashes when it is left out)
            optional: false
