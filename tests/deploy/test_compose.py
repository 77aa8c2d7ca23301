"""deploy/compose.yaml (server + Prometheus + Grafana) checked without a Docker engine: every
file it mounts or builds exists, and the services point at each other by the names, ports
and paths the shipped configs use."""

from __future__ import annotations

import argparse
import re
from pathlib import Path, PurePosixPath
from typing import Any

import yaml

from geco_server.runtime.settings import ServerSettings, settings_from

from .dockerfile import parse_dockerfile
from .shipped import COMPOSE, COMPOSE_GPU, DASHBOARD, DEPLOY, DOCKERFILE, PROMETHEUS_CONFIG


def _compose() -> dict[str, Any]:
    return yaml.safe_load(COMPOSE.read_text())


def _mounts(service: dict[str, Any]) -> dict[str, Path]:
    """Container path → host path of a service's bind mounts (relative to deploy/)."""
    mounts = {}
    for volume in service.get("volumes", []):
        source, target, *_ = volume.split(":")
        if source.startswith("."):
            mounts[target] = (DEPLOY / source).resolve()
    return mounts


def _host_path(service: dict[str, Any], container_path: str) -> Path:
    path = PurePosixPath(container_path)
    for target, source in _mounts(service).items():
        if path == PurePosixPath(target) or PurePosixPath(target) in path.parents:
            return source / path.relative_to(target)
    raise AssertionError(f"{container_path} is in no bind mount of {service.get('image')}")


def _seconds(duration: str) -> float:
    match = re.fullmatch(r"(\d+)(s|m)", duration)
    assert match, duration
    return int(match.group(1)) * (60 if match.group(2) == "m" else 1)


def _settings(env: dict[str, str]) -> ServerSettings:
    keys = {"GECO_" + name.upper() for name in ServerSettings.model_fields}
    assert set(env) <= keys, set(env) - keys
    return settings_from(argparse.Namespace(), environ=env)


def test_compose_runs_the_server_prometheus_and_grafana() -> None:
    services = _compose()["services"]
    assert set(services) == {"geco", "prometheus", "grafana"}
    geco = services["geco"]
    assert (DEPLOY / geco["build"]["context"]).resolve() / geco["build"]["dockerfile"] == DOCKERFILE
    stages = {stage.name for stage in parse_dockerfile(DOCKERFILE.read_text()).stages}
    assert f"torch-{geco['build']['args']['VARIANT']}" in stages
    assert {"8000:8000", "8001:8001"} <= set(geco["ports"])
    settings = _settings(geco["environment"])
    # docker stop waits stop_grace_period, then kills: longer than the drain
    assert _seconds(geco["stop_grace_period"]) > settings.shutdown_grace_s
    assert geco.get("init") is True  # SIGTERM reaches the server even while it loads


def test_prometheus_service_uses_the_shipped_config() -> None:
    services = _compose()["services"]
    prometheus = services["prometheus"]
    (config_flag,) = [c for c in prometheus["command"] if c.startswith("--config.file=")]
    assert _host_path(prometheus, config_flag.split("=", 1)[1]) == PROMETHEUS_CONFIG
    config = yaml.safe_load(PROMETHEUS_CONFIG.read_text())
    for rule_file in config["rule_files"]:
        assert (PROMETHEUS_CONFIG.parent / rule_file).is_file()
    (job,) = [j for j in config["scrape_configs"] if j["job_name"] == "geco-serve"]
    (target,) = job["static_configs"][0]["targets"]
    host, port = target.split(":")
    assert host in services  # compose's DNS name of the server
    dockerfile_env = " ".join(
        i.value for i in parse_dockerfile(DOCKERFILE.read_text()).final().instructions
        if i.keyword == "ENV"
    )  # fmt: skip
    assert f"GECO_HTTP_PORT={port}" in dockerfile_env
    assert job.get("metrics_path", "/metrics") == "/metrics"


def test_grafana_provisions_the_datasource_and_the_dashboard() -> None:
    services = _compose()["services"]
    grafana = services["grafana"]
    provisioning = _host_path(grafana, "/etc/grafana/provisioning")
    (datasource,) = yaml.safe_load((provisioning / "datasources" / "prometheus.yaml").read_text())[
        "datasources"
    ]
    assert datasource["type"] == "prometheus"
    assert datasource["url"] == "http://prometheus:9090"
    assert "prometheus" in services and "9090:9090" in services["prometheus"]["ports"]
    (provider,) = yaml.safe_load((provisioning / "dashboards" / "geco.yaml").read_text())[
        "providers"
    ]
    folder = _host_path(grafana, provider["options"]["path"])
    assert DASHBOARD.parent == folder and DASHBOARD.is_file()
    home = grafana["environment"]["GF_DASHBOARDS_DEFAULT_HOME_DASHBOARD_PATH"]
    assert _host_path(grafana, home) == DASHBOARD


def test_gpu_override_builds_and_runs_the_cuda_variant() -> None:
    gpu = yaml.safe_load(COMPOSE_GPU.read_text())["services"]["geco"]
    assert gpu["build"]["args"]["VARIANT"] == "cuda"
    assert _settings(gpu["environment"]).device == "cuda"
    (device,) = gpu["deploy"]["resources"]["reservations"]["devices"]
    assert device["driver"] == "nvidia" and "gpu" in device["capabilities"]
