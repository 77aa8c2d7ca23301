# Prometheus scraping GeCO Serve (deploy/compose.yaml mounts this folder at /etc/prometheus).
# The server exports geco_* metrics on its HTTP port at /metrics, without the API key.
# On Kubernetes with the Prometheus Operator use deploy/k8s/base/servicemonitor.yaml and
# prometheusrule.yaml instead: the job label is the Service name, geco-serve, there too, so
# the alert rules and the Grafana dashboard work unchanged.
global:
  scrape_interval: 15s
  evaluation_interval: 15s

rule_files:
  - alerts.yml

# No Alertmanager here: alerts show in Prometheus (Alerts page, ALERTS series) and Grafana.
# Point `alerting.alertmanagers` at yours to be notified.

scrape_configs:
  - job_name: geco-serve
    metrics_path: /metrics
    static_configs:
      - targets: ["geco:8000"]
