# GeCO Serve with Prometheus and Grafana on one machine:
#
#   make image && docker compose -f deploy/compose.yaml up           # CPU image (make image
#                                                     # builds it where no registry answers)
#   docker compose -f deploy/compose.yaml up --build                 # CPU image
#   docker compose -f deploy/compose.yaml -f deploy/compose.gpu.yaml up --build   # CUDA image,
#                                                     # one GPU (needs the NVIDIA container toolkit)
#
# Server: HTTP + WebSocket http://localhost:8000, gRPC localhost:8001.
# Prometheus: http://localhost:9090 (alerts under /alerts). Grafana: http://localhost:3000,
# dashboard "GeCO / GeCO Serve" (anonymous viewer; admin / $GRAFANA_ADMIN_PASSWORD or admin).
name: geco-serve

services:
  geco:
    build:
      context: ..
      dockerfile: Dockerfile
      args:
        VARIANT: cpu
    image: geco-serve:0.1.0
    # The image's command is `geco-serve` with GECO_HOST=0.0.0.0; settings go in as GECO_* env.
    environment:
      GECO_LOG_FORMAT: json
      GECO_SHUTDOWN_GRACE_S: "30"
      GECO_THREADS: "1"
      # API keys: put one key per line in deploy/secrets/api-keys and uncomment both blocks.
      # GECO_API_KEY_FILE: /run/secrets/geco_api_keys
    # secrets: [geco_api_keys]
    # Published on every interface by default (robots on other machines); set
    # GECO_PUBLISH_ADDRESS=127.0.0.1 to keep the server to this machine, and the two
    # GECO_PUBLISH_*_PORT variables to publish on other host ports.
    ports:
      - "${GECO_PUBLISH_ADDRESS:-0.0.0.0}:${GECO_PUBLISH_HTTP_PORT:-8000}:8000"
      - "${GECO_PUBLISH_ADDRESS:-0.0.0.0}:${GECO_PUBLISH_GRPC_PORT:-8001}:8001"
    # SIGTERM drains for up to GECO_SHUTDOWN_GRACE_S; Docker's default 10 s would cut it short.
    stop_grace_period: 40s
    # A tiny init as PID 1 forwards SIGTERM to the server, even while it is still loading
    # (before the server's own handler is installed, PID 1 would ignore it).
    init: true
    # healthcheck: the image's HEALTHCHECK (GET /readyz).
    restart: unless-stopped

  prometheus:
    image: prom/prometheus:v2.55.1
    command:
      - --config.file=/etc/prometheus/prometheus.yml
      - --storage.tsdb.path=/prometheus
      - --storage.tsdb.retention.time=15d
      - --web.enable-lifecycle
    volumes:
      - ./prometheus:/etc/prometheus:ro
      - prometheus-data:/prometheus
    ports:
      - "9090:9090"
    depends_on:
      - geco
    restart: unless-stopped

  grafana:
    image: grafana/grafana-oss:11.3.1
    environment:
      GF_SECURITY_ADMIN_PASSWORD: ${GRAFANA_ADMIN_PASSWORD:-admin}
      GF_AUTH_ANONYMOUS_ENABLED: "true"
      GF_AUTH_ANONYMOUS_ORG_ROLE: Viewer
      GF_DASHBOARDS_DEFAULT_HOME_DASHBOARD_PATH: /etc/grafana/dashboards/geco-serve.json
    volumes:
      - ./grafana/provisioning:/etc/grafana/provisioning:ro
      - ./grafana/dashboards:/etc/grafana/dashboards:ro
      - grafana-data:/var/lib/grafana
    ports:
      - "3000:3000"
    depends_on:
      - prometheus
    restart: unless-stopped

# secrets:
#   geco_api_keys:
#     file: ./secrets/api-keys

volumes:
  prometheus-data:
  grafana-data:
