# Loads every dashboard JSON under /etc/grafana/dashboards (deploy/grafana/dashboards).
apiVersion: 1
providers:
  - name: geco-serve
    folder: GeCO
    type: file
    disableDeletion: true
    allowUiUpdates: false
    updateIntervalSeconds: 30
    options:
      path: /etc/grafana/dashboards
