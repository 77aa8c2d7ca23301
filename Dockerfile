# syntax=docker/dockerfile:1
#
# GeCO Serve: `geco-serve` of the bundled model repository, HTTP + WebSocket on 8000 and
# gRPC on 8001 (DESIGN.md §5), as a non-root user.
#
#   make image                                                           # CPU, any engine
#   docker build -t geco-serve:0.1.0 .                                   # CPU (default)
#   docker build -t geco-serve:0.1.0-cuda --build-arg VARIANT=cuda .     # CUDA
#   docker run --rm -p 8000:8000 -p 8001:8001 geco-serve:0.1.0 [geco-serve flags…]
#
# Build arguments: PYTHON_IMAGE (a Debian bookworm base with Python 3.11 as `python`), and the
# index the CPU torch wheel comes from, TORCH_INDEX_URL (PyTorch's CPU index) plus
# TORCH_EXTRA_INDEX_URL (space-separated, none by default) — point them at a mirror on a
# machine without a route to PyTorch's index. Every other `pip install` reads pip's own
# configuration: `make image` (deploy/image/build.py) mounts the host's into the build (podman)
# and builds the base image with debootstrap where no registry provides one. The same file
# builds under Docker (BuildKit) and podman/buildah.
#
# Every `geco-serve` flag is also a GECO_* environment variable (`geco-serve --help`); the
# arguments of `docker run` are appended to `geco-serve`. `docker stop` sends SIGTERM straight
# to the server (exec form, no shell in between): readiness goes false, in-flight requests
# finish within GECO_SHUTDOWN_GRACE_S (30 s), then it exits 0 — give `docker stop -t 40`
# (compose: stop_grace_period) more than that, or Docker kills it after its default 10 s.
# `docker run --init` (compose: init: true) also forwards a SIGTERM that arrives while the
# models are still loading, before the server's handler is installed.
#
# tests/deploy/test_container.py builds and runs the image for real (`make image`); and
# tests/deploy/test_dockerfile.py runs this file's install and start steps in a fresh virtual
# environment: keep its RUN steps plain commands (`a && b`, a leading PIP_*=value).

ARG PYTHON_IMAGE=python:3.11-slim-bookworm
# cpu: the CPU-only torch wheel (small image). cuda: PyPI's Linux torch wheel, which bundles
# the CUDA runtime libraries; the host needs only the NVIDIA driver and container toolkit.
ARG VARIANT=cpu
ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu
ARG TORCH_EXTRA_INDEX_URL=

# --- torch, one stage per variant (only the selected one is built) ------------------------
FROM ${PYTHON_IMAGE} AS torch-cpu
ARG TORCH_INDEX_URL
ARG TORCH_EXTRA_INDEX_URL
RUN python -m venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH
# pip reads PIP_EXTRA_INDEX_URL as a space-separated list (empty: none).
RUN PIP_EXTRA_INDEX_URL="${TORCH_EXTRA_INDEX_URL}" \
    pip install --no-cache-dir --index-url "${TORCH_INDEX_URL}" torch==2.13.0

FROM ${PYTHON_IMAGE} AS torch-cuda
RUN python -m venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH
RUN pip install --no-cache-dir torch==2.13.0

# --- the project: geco-client (the local client/ folder) and geco-serve -------------------
# The stage name comes from VARIANT (torch-cpu or torch-cuda above), which hadolint cannot see.
# hadolint ignore=DL3006
FROM torch-${VARIANT} AS builder
WORKDIR /src
COPY pyproject.toml README.md ./
COPY client/ client/
COPY geco/ geco/
COPY server/ server/
# The tracing extra: OpenTelemetry's SDK and OTLP exporters, used only when OTEL_* ask.
# hadolint ignore=DL3013
RUN pip install --no-cache-dir ./client ".[tracing]"

# --- runtime: the virtual environment, the model repository, a non-root user --------------
FROM ${PYTHON_IMAGE} AS runtime
ARG VARIANT
LABEL org.opencontainers.image.title="geco-serve" \
      org.opencontainers.image.description="GeCO robot policy server: WebSocket (openpi), HTTP and gRPC" \
      org.opencontainers.image.version="0.1.0" \
      org.opencontainers.image.licenses="Apache-2.0"
RUN groupadd --system --gid 10001 geco \
    && useradd --system --uid 10001 --gid geco --create-home --home-dir /home/geco \
        --shell /usr/sbin/nologin geco
COPY --from=builder /opt/venv /opt/venv
COPY deploy/docker/healthcheck.py /usr/local/lib/geco/healthcheck.py
# The whole model repository: every checkpoint folder under models/ is served by its name.
COPY models/ /srv/geco/models/
WORKDIR /srv/geco
ENV PATH=/opt/venv/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    GECO_MODEL_REPOSITORY=/srv/geco/models \
    GECO_HOST=0.0.0.0 \
    GECO_HTTP_PORT=8000 \
    GECO_GRPC_PORT=8001 \
    GECO_DEVICE=${VARIANT} \
    GECO_LOG_FORMAT=json \
    NVIDIA_VISIBLE_DEVICES=all \
    NVIDIA_DRIVER_CAPABILITIES=compute,utility
USER 10001:10001
EXPOSE 8000 8001
STOPSIGNAL SIGTERM
# Ready = every model loaded and warmed up, and not draining (GET /readyz on GECO_HTTP_PORT).
HEALTHCHECK --interval=10s --timeout=5s --start-period=60s --retries=3 \
    CMD ["python", "/usr/local/lib/geco/healthcheck.py"]
ENTRYPOINT ["geco-serve"]
CMD []
