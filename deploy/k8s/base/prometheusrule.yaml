# The recording and alert rules of deploy/prometheus/alerts.yml for the Prometheus Operator
# (the same groups, kept identical by tests/deploy). Your Prometheus's ruleSelector must match
# these labels (kube-prometheus-stack: add its `release` label).
apiVersion: monitoring.coreos.com/v1
kind: PrometheusRule
metadata:
  name: geco-serve
  labels:
    app.kubernetes.io/name: geco-serve
    app.kubernetes.io/part-of: geco
spec:
  groups:
  - name: geco-serve.recording
    rules:
    - record: geco:request_duration_seconds:p99_5m
      expr: >-
        histogram_quantile(0.99, sum by (model, le) (rate(geco_request_duration_seconds_bucket{transport!="http_score"}[5m])))
    - record: geco:ood_flag_ratio:rate5m
      expr: >-
        sum by (model) (rate(geco_ood_flags_total[5m])) / sum by (model) (rate(geco_nfe_count[5m]))
    - record: geco:ood_flag_ratio:rate1d
      expr: >-
        sum by (model) (rate(geco_ood_flags_total[1d])) / sum by (model) (rate(geco_nfe_count[1d]))
    - record: geco:nfe_at_budget_ratio:rate10m
      expr: >-
        sum by (model) (rate(geco_budget_exhausted_total[10m])) / sum by (model) (rate(geco_nfe_count[10m]))
  - name: geco-serve.alerts
    rules:
    - alert: GecoServerDown
      expr: up{job="geco-serve"} == 0 or absent(up{job="geco-serve"})
      for: 1m
      labels:
        severity: critical
      annotations:
        summary: GeCO Serve target {{ $labels.instance }} is down or not scraped
        description: >-
          Prometheus cannot scrape /metrics of the geco-serve job (or finds no target at all) for 1 minute:
          the process is not running, not listening, or unreachable.
    - alert: GecoHighP99Latency
      expr: geco:request_duration_seconds:p99_5m > 0.25
      for: 10m
      labels:
        severity: warning
      annotations:
        summary: p99 latency of model {{ $labels.model }} is {{ $value | humanizeDuration }}
        description: >-
          The 5-minute p99 of end-to-end request time (WebSocket, HTTP and gRPC, batch scoring excluded)
          has been above 250 ms for 10 minutes. Robots replan late.
    - alert: GecoOODRateSpike
      # Relative to the model's calibrated per-call false-alarm rate (see deploy/prometheus).
      expr: >-
        geco:ood_flag_ratio:rate5m > on (model) (2.5 * max by (model) (geco_ood_false_alarm_rate))
        and geco:ood_flag_ratio:rate5m > 0.25
        and sum by (model) (increase(geco_nfe_count[5m])) >= 20
      for: 5m
      labels:
        severity: warning
      annotations:
        summary: >-
          {{ $value | humanizePercentage }} of model {{ $labels.model }}'s answers are flagged OOD
        description: >-
          Over the last 5 minutes more than 2.5 times the model's calibrated false-alarm rate (and
          over 25%) of at least 20 answers carry ood=true: robots see observations unlike the
          training data.
    - alert: GecoQueueSaturated
      expr: max by (model) (geco_queue_depth / geco_queue_capacity) > 0.8
      for: 2m
      labels:
        severity: warning
      annotations:
        summary: Queue of model {{ $labels.model }} is {{ $value | humanizePercentage }} full
        description: >-
          The scheduler queue has stayed above 80% of its capacity for 2 minutes; when it is full, requests
          are refused with 503 / RESOURCE_EXHAUSTED.
    - alert: GecoRequestsShed
      expr: >-
        sum by (model) (rate(geco_requests_total{outcome=~"overloaded|deadline"}[5m])) > 0
      for: 2m
      labels:
        severity: warning
      annotations:
        summary: Model {{ $labels.model }} refuses or drops {{ $value | humanize }} requests/s
        description: Requests answered 503 (queue full) or 504 (past their deadline) for 2 minutes.
    - alert: GecoNFEAtBudget
      expr: >-
        geco:nfe_at_budget_ratio:rate10m > 0.5 and sum by (model) (increase(geco_nfe_count[10m])) >= 20
      for: 10m
      labels:
        severity: warning
      annotations:
        summary: >-
          {{ $value | humanizePercentage }} of model {{ $labels.model }}'s requests run the whole step
          budget
        description: >-
          More than half the requests stop at K_max without the field norm reaching the tolerance: latency
          is at its worst and the answers are not converged.
