# Grafana data source for deploy/compose.yaml: the Prometheus service of the same project.
apiVersion: 1
datasources:
  - name: Prometheus
    uid: prometheus
    type: prometheus
    access: proxy
    url: http://prometheus:9090
    isDefault: true
    editable: false
    jsonData:
      timeInterval: 15s  # the scrape interval, so $__rate_interval covers at least 4 scrapes
