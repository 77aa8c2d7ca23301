# Prometheus Operator: scrape /metrics of the geco-serve Service's http port (job="geco-serve",
# the job deploy/prometheus/alerts.yml and the Grafana dashboard expect). Your Prometheus's
# serviceMonitorSelector must match these labels (kube-prometheus-stack: add its `release` label).
apiVersion: monitoring.coreos.com/v1
kind: ServiceMonitor
metadata:
  name: geco-serve
  labels:
    app.kubernetes.io/name: geco-serve
    app.kubernetes.io/part-of: geco
spec:
  selector:
    matchLabels:
      app.kubernetes.io/name: geco-serve
      app.kubernetes.io/component: server
  endpoints:
    - port: http
      path: /metrics
      interval: 15s
      scrapeTimeout: 10s
