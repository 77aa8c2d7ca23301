# Stateless replicas of `geco serve` (the image's command), spread over nodes.
# Probes: startup = gRPC health on 8001 (SERVING once every model is loaded and warmed up),
# readiness = GET /readyz (false while loading or draining), liveness = GET /healthz.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: geco-serve
  labels:
    app.kubernetes.io/name: geco-serve
    app.kubernetes.io/component: server
    app.kubernetes.io/part-of: geco
spec:
  replicas: 2
  revisionHistoryLimit: 5
  selector:
    matchLabels:
      app.kubernetes.io/name: geco-serve
  strategy:
    type: RollingUpdate
    rollingUpdate:
      maxSurge: 1
      maxUnavailable: 0
  template:
    metadata:
      labels:
        app.kubernetes.io/name: geco-serve
        app.kubernetes.io/component: server
        app.kubernetes.io/part-of: geco
    spec:
      # preStop sleep 5 s (Service endpoints drop the pod before the drain starts) + drain
      # GECO_SHUTDOWN_GRACE_S 30 s (in-flight requests finish) + 5 s to stop = 40 s.
      terminationGracePeriodSeconds: 40
      automountServiceAccountToken: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      topologySpreadConstraints:
        - maxSkew: 1
          topologyKey: kubernetes.io/hostname
          whenUnsatisfiable: ScheduleAnyway
          labelSelector:
            matchLabels:
              app.kubernetes.io/name: geco-serve
      containers:
        - name: geco-serve
          image: geco-serve:0.1.0
          imagePullPolicy: IfNotPresent
          envFrom:
            - configMapRef:
                name: geco-serve-config
          ports:
            - name: http
              containerPort: 8000
              protocol: TCP
            - name: grpc
              containerPort: 8001
              protocol: TCP
          startupProbe:
            grpc:
              port: 8001
            periodSeconds: 2
            failureThreshold: 90
          readinessProbe:
            httpGet:
              path: /readyz
              port: http
            periodSeconds: 5
            timeoutSeconds: 3
            failureThreshold: 2
          livenessProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 10
            timeoutSeconds: 5
            failureThreshold: 3
          lifecycle:
            preStop:
              sleep:
                seconds: 5
          resources:
            requests:
              cpu: "1"
              memory: 1Gi
            limits:
              cpu: "2"
              memory: 2Gi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: api-keys
              mountPath: /etc/geco/api-keys
              readOnly: true
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: api-keys
          secret:
            secretName: geco-serve-api-keys
            defaultMode: 288  # 0440: read-only for the fsGroup
        - name: tmp
          emptyDir:
            sizeLimit: 256Mi
