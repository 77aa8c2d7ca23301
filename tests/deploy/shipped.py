"""The shipped deployment files the tests read (paths in the checkout), and YAML loading."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import yaml

ROOT = Path(__file__).resolve().parents[2]
DEPLOY = ROOT / "deploy"
DOCKERFILE = ROOT / "Dockerfile"
DOCKERIGNORE = ROOT / ".dockerignore"
PROMETHEUS_DIR = DEPLOY / "prometheus"
PROMETHEUS_CONFIG = PROMETHEUS_DIR / "prometheus.yml"
DASHBOARD = DEPLOY / "grafana" / "dashboards" / "geco-serve.json"
HEALTHCHECK_SCRIPT = DEPLOY / "docker" / "healthcheck.py"
K8S = DEPLOY / "k8s"
K8S_BASE = K8S / "base"
K8S_OVERLAYS = {name: K8S / "overlays" / name for name in ("cpu", "gpu", "podman")}
KSERVE = sorted((DEPLOY / "kserve").glob("*.yaml"))
COMPOSE = DEPLOY / "compose.yaml"
COMPOSE_GPU = DEPLOY / "compose.gpu.yaml"

MODEL = "toy-multimodal"
#: The ports the shipped files name (Triton's convention); a test server's own free ports
#: stand in for them.
HTTP_PORT, GRPC_PORT = 8000, 8001


def load_yaml_documents(path: Path) -> list[dict[str, Any]]:
    return [doc for doc in yaml.safe_load_all(path.read_text()) if doc]
