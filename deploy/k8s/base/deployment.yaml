# Stateless replicas of `geco-serve` (the image's command), spread over nodes.
# Probes: startup = gRPC health on 8001 (SERVING once every model is loaded and warmed up),
# readiness = GET /readyz (false while loading or draining), liveness = GET /healthz.
#
# Rollouts lose no request (benchmarks/rolling: 3 replicas behind a load balancer, 16 robots
# on every transport, each replica drained and restarted in turn: 0 lost, 0 errors) when:
# - a pod leaves the endpoints BEFORE it refuses anything: a draining server refuses new
#   work (503 / UNAVAILABLE / a 503 WebSocket handshake), and a refused gRPC call is not
#   retried by the proxies in between. So on SIGTERM the server is a lame duck first
#   (GECO_LAME_DUCK_S, configmap.yaml): unready but serving, while the terminating pod leaves
#   the Service's endpoints and kube-proxy/ingresses (and balancers that only health-check
#   it) stop routing to it; only then does it drain. The same phase as a preStop sleep, inside
#   the server, so it also holds where no preStop runs (podman kube play) and turns the
#   probes unready for whoever polls them.
# - the next old pod goes only once the new one takes traffic: maxUnavailable 0, one surge
#   pod, and minReadySeconds for the new endpoint to reach every proxy.
# - WebSocket clients reconnect: a session is pinned to its pod, and the drain closes it with
#   1012 once it owes no answer (geco_client reconnects and resends; the stock openpi client
#   raises ConnectionClosed: robots on it need their own reconnect).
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
  # A new pod counts as available (and the next old one may go) 5 s after it is Ready: the
  # time for its endpoint to reach the proxies, as the lame duck is for leaving them.
  minReadySeconds: 5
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
      # Lame duck GECO_LAME_DUCK_S 5 s (Service endpoints drop the pod before the drain
      # starts) + drain GECO_SHUTDOWN_GRACE_S 30 s (in-flight requests finish) + 5 s to stop
      # = 40 s. A drain takes ~1-4 s in practice (benchmarks/rolling); the rest is headroom.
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
          # Ready within 2 s of the startup probe's success (a restarted replica is ready in
          # ~5 s on 2 cores); unready after 2 failed probes for any other reason.
          readinessProbe:
            httpGet:
              path: /readyz
              port: http
            periodSeconds: 2
            timeoutSeconds: 2
            failureThreshold: 2
          livenessProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 10
            timeoutSeconds: 5
            failureThreshold: 3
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
