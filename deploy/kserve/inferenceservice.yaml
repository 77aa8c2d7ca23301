# KServe: the GeCO Serve image as a custom predictor speaking the Open Inference Protocol over
# REST (/v2, what tritonclient.http and KServe's v2 clients send) on its HTTP port.
#   kubectl apply -f deploy/kserve/inferenceservice.yaml
#   curl -H "Host: geco-serve.<namespace>.<domain>" http://<ingress>/v2/models/toy-multimodal/ready
# Serverless (Knative) mode serves exactly one container port; for the gRPC Open Inference
# Protocol use inferenceservice-grpc.yaml. The models are the ones bundled in the image; to
# serve a model repository from storage instead, add `storageUri:` (KServe's storage
# initializer mounts it at /mnt/models) and set GECO_MODEL_REPOSITORY=/mnt/models.
apiVersion: serving.kserve.io/v1beta1
kind: InferenceService
metadata:
  name: geco-serve
  labels:
    app.kubernetes.io/name: geco-serve
    app.kubernetes.io/part-of: geco
  annotations:
    # KServe's Prometheus scraping of the predictor's own metrics (geco_* on /metrics).
    serving.kserve.io/enable-prometheus-scraping: "true"
    prometheus.kserve.io/port: "8000"
    prometheus.kserve.io/path: /metrics
spec:
  predictor:
    minReplicas: 1
    maxReplicas: 4
    # Knative scales on in-flight requests per replica; the server batches them itself.
    scaleMetric: concurrency
    scaleTarget: 16
    timeout: 60
    containers:
      - name: kserve-container
        image: geco-serve:0.1.0
        env:
          - name: GECO_HOST
            value: "0.0.0.0"
          - name: GECO_HTTP_PORT
            value: "8000"
          - name: GECO_GRPC_PORT
            value: "8001"
          - name: GECO_THREADS
            value: "1"
          - name: GECO_SHUTDOWN_GRACE_S
            value: "30"
        ports:
          - name: http1
            containerPort: 8000
            protocol: TCP
        # Knative allows probes on the serving port only (this one).
        readinessProbe:
          httpGet:
            path: /v2/health/ready
            port: 8000
          periodSeconds: 5
        livenessProbe:
          httpGet:
            path: /v2/health/live
            port: 8000
          periodSeconds: 10
          failureThreshold: 3
        resources:
          requests:
            cpu: "1"
            memory: 1Gi
          limits:
            cpu: "2"
            memory: 2Gi
        securityContext:
          runAsNonRoot: true
          runAsUser: 10001
          allowPrivilegeEscalation: false
          capabilities:
            drop: ["ALL"]
