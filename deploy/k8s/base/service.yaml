# One ClusterIP Service for HTTP + WebSocket (8000) and gRPC (8001), and a headless one for
# gRPC clients that balance across pods themselves (a gRPC channel is one long-lived HTTP/2
# connection, so a ClusterIP spreads channels, not calls): dns:///geco-serve-headless:8001
# with the round_robin policy, or a service mesh that reads appProtocol.
apiVersion: v1
kind: Service
metadata:
  name: geco-serve
  labels:
    app.kubernetes.io/name: geco-serve
    app.kubernetes.io/component: server
    app.kubernetes.io/part-of: geco
spec:
  type: ClusterIP
  selector:
    app.kubernetes.io/name: geco-serve
  ports:
    - name: http
      port: 8000
      targetPort: http
      protocol: TCP
      appProtocol: http
    - name: grpc
      port: 8001
      targetPort: grpc
      protocol: TCP
      appProtocol: grpc
---
apiVersion: v1
kind: Service
metadata:
  name: geco-serve-headless
  labels:
    app.kubernetes.io/name: geco-serve
    app.kubernetes.io/component: server-headless
    app.kubernetes.io/part-of: geco
spec:
  clusterIP: None
  selector:
    app.kubernetes.io/name: geco-serve
  ports:
    - name: grpc
      port: 8001
      targetPort: grpc
      protocol: TCP
      appProtocol: grpc
