# KServe: the GeCO Serve image as a custom predictor speaking the Open Inference Protocol over
# gRPC (inference.GRPCInferenceService, what tritonclient.grpc sends) on port 8001.
# RawDeployment mode (a plain Deployment and Service, no Knative): the gRPC port is the
# serving port and the probes may use the HTTP port beside it.
#   kubectl apply -f deploy/kserve/inferenceservice-grpc.yaml
apiVersion: serving.kserve.io/v1beta1
kind: InferenceService
metadata:
  name: geco-serve-grpc
  labels:
    app.kubernetes.io/name: geco-serve
    app.kubernetes.io/part-of: geco
  annotations:
    serving.kserve.io/deploymentMode: RawDeployment
    serving.kserve.io/enable-prometheus-scraping: "true"
    prometheus.kserve.io/port: "8000"
    prometheus.kserve.io/path: /metrics
spec:
  predictor:
    minReplicas: 1
    maxReplicas: 4
    # The drain (GECO_SHUTDOWN_GRACE_S) plus 5 s: a plain Deployment in this mode.
    terminationGracePeriodSeconds: 35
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
          - name: h2c
            containerPort: 8001
            protocol: TCP
        readinessProbe:
          grpc:
            port: 8001
          periodSeconds: 5
        livenessProbe:
          httpGet:
            path: /healthz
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
