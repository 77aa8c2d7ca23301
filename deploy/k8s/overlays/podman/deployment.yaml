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
          # not: the same GET /healthz from the image's Python.
          livenessProbe:
            httpGet: null
            exec:
              command:
                - python
                - -c
                - "import urllib.request as u; u.urlopen('http://127.0.0.1:8000/healthz', timeout=4)"
      volumes:
        - name: api-keys
          secret:
            secretName: geco-serve-api-keys
            # podman 4.3 reads this field unconditionally (it crashes when it is left out)
            optional: false
