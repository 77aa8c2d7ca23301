"""deploy/compose.yaml (server + Prometheus + Grafana): every file it mounts or builds exists,
the services point at each other by the names, ports and paths the shipped configs use, and
a real compose tool (podman-compose, Debian's; ``docker compose`` where Docker runs) reads the
whole file and brings up the server from the built image, with Debian's Prometheus scraping
it with the shipped config (the Prometheus and Grafana images need a registry)."""

from __future__ import annotations

import argparse
import os
import re
import shlex
import shutil
import subprocess
from collections.abc import Iterator
from pathlib import Path, PurePosixPath
from typing import Any

import httpx
import pytest
import yaml
from server_harness import free_ports
from waiting import Unmet, wait_for

from geco_server.runtime.settings import ServerSettings, settings_from

from .containers import BUILD_TIMEOUT_S, STOP_GRACE_S, BuiltImage
from .dockerfile import parse_dockerfile
from .processes import stop_process
from .prometheus import prometheus_config_for, start_prometheus
from .shipped import (
    COMPOSE,
    COMPOSE_GPU,
    DASHBOARD,
    DEPLOY,
    DOCKERFILE,
    MODEL,
    PROMETHEUS_CONFIG,
    ROOT,
)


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


def _interpolate(value: str, env: dict[str, str]) -> str:
    """Compose's ``${VAR:-default}``."""
    return re.sub(
        r"\$\{([A-Za-z_][A-Za-z0-9_]*):-([^}]*)\}", lambda m: env.get(m[1]) or m[2], value
    )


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
    ports = {_interpolate(p, {}) for p in geco["ports"]}
    assert {"0.0.0.0:8000:8000", "0.0.0.0:8001:8001"} <= ports  # by default: every interface
    local = {"GECO_PUBLISH_ADDRESS": "127.0.0.1", "GECO_PUBLISH_HTTP_PORT": "18000"}
    assert "127.0.0.1:18000:8000" in {_interpolate(p, local) for p in geco["ports"]}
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


# --- a real compose tool ---------------------------------------------------------------------


class ComposeTool:
    """podman-compose with this machine's podman flags, or ``docker compose``."""

    def __init__(self, image: BuiltImage, project: str, env: dict[str, str]) -> None:
        engine = image.engine
        self.env = {**os.environ, **env}
        if engine.is_podman:
            tool = shutil.which("podman-compose")
            if tool is None:
                pytest.skip("no podman-compose (Debian's package; .ci/run installs it)")
            self.argv = [tool, "-p", project, "-f", str(COMPOSE)]
            if engine.argv[1:]:
                self.argv.append(f"--podman-args={shlex.join(engine.argv[1:])}")
            self.argv.append(f"--podman-run-args={shlex.join(engine.run_flags)}")
        else:
            if subprocess.run(["docker", "compose", "version"], capture_output=True).returncode:
                pytest.skip("Docker runs here but has no compose plugin")
            self.argv = ["docker", "compose", "-p", project, "-f", str(COMPOSE)]
        self.is_podman = engine.is_podman

    def __call__(self, *args: str, timeout: float = 180.0) -> subprocess.CompletedProcess[str]:
        done = subprocess.run(
            [*self.argv, *args], capture_output=True, text=True, timeout=timeout,
            env=self.env, cwd=ROOT, check=False, stdin=subprocess.DEVNULL,
        )  # fmt: skip
        assert done.returncode == 0, f"{args}: {done.stdout[-3000:]}\n{done.stderr[-3000:]}"
        return done

    def validate(self) -> str:
        """The whole file as the tool reads it: ``config`` (docker), or podman-compose's
        dry run of ``up`` for every service (1.0.3 has no ``config``)."""
        if self.is_podman:
            return self("--dry-run", "up", "-d", "--no-build").stdout
        return self("config", "--quiet").stdout


@pytest.fixture
def compose_stack(image: BuiltImage) -> Iterator[tuple[ComposeTool, int, int]]:
    http_port, grpc_port = free_ports(2)
    env = {
        "GECO_PUBLISH_ADDRESS": "127.0.0.1",
        "GECO_PUBLISH_HTTP_PORT": str(http_port),
        "GECO_PUBLISH_GRPC_PORT": str(grpc_port),
    }
    project = f"geco-test-{os.getpid()}"
    tool = ComposeTool(image, project, env)
    try:
        yield tool, http_port, grpc_port
    finally:
        subprocess.run(
            [*tool.argv, "down", "-t", "0"], capture_output=True, timeout=300, env=tool.env,
            cwd=ROOT, check=False, stdin=subprocess.DEVNULL,
        )  # fmt: skip
        if tool.is_podman:  # podman-compose 1.0.3's down leaves the project's network
            image.engine.run("network", "rm", "-f", f"{project}_default", check=False)


@pytest.mark.slow
@pytest.mark.timeout(int(BUILD_TIMEOUT_S) + 240)
@pytest.mark.image
@pytest.mark.deploy
def test_compose_tool_brings_up_the_server_and_prometheus_scrapes_it(
    compose_stack: tuple[ComposeTool, int, int],
    prometheus_binary: str,
    tmp_path: Path,
) -> None:
    tool, http_port, _ = compose_stack
    plan = tool.validate()
    if tool.is_podman:  # every service became a `podman run` of the image it names
        for image_name in ("geco-serve:0.1.0", "prom/prometheus:", "grafana/grafana-oss:"):
            assert image_name in plan, plan
        assert f"-p 127.0.0.1:{http_port}:8000" in plan and "--init" in plan, plan
    tool("up", "-d", "--no-build", "geco")  # the image make image built (geco-serve:0.1.0)
    base = f"http://127.0.0.1:{http_port}"
    with httpx.Client(base_url=base, timeout=5.0, trust_env=False) as client:
        wait_for(
            lambda: client.get("/readyz").status_code == 200, 90, "compose's server ready",
            interval_s=0.2, ignore=(httpx.HTTPError,),
        )  # fmt: skip
        body = {"observation/state": [1.0, 0.0], "prompt": "go to target 0"}
        assert client.post(f"/v1/models/{MODEL}/infer", json=body).status_code == 200

    config = prometheus_config_for([f"127.0.0.1:{http_port}"], tmp_path)
    prom = start_prometheus(prometheus_binary, config, tmp_path)
    try:

        def scraped() -> bool | Unmet:
            up = prom.query('up{job="geco-serve"}')
            answered = prom.query(f'sum(geco_requests_total{{model="{MODEL}"}})')
            got = (up and up[0]["value"][1], answered and answered[0]["value"][1])
            return got == ("1", "1") or Unmet(f"up, requests: {got}")

        wait_for(scraped, 60, "Prometheus to scrape the compose server", interval_s=0.5)
    finally:
        stop_process(prom.process, 15)
    # compose's stop: SIGTERM, drain, exit 0 well inside stop_grace_period
    tool("stop", "-t", str(STOP_GRACE_S), "geco", timeout=STOP_GRACE_S + 60)
    name = (
        next(line.split()[-1] for line in tool("ps").stdout.splitlines() if "geco" in line)
        if not tool.is_podman
        else f"geco-test-{os.getpid()}_geco_1"
    )
    engine = "podman" if tool.is_podman else "docker"
    code = subprocess.run(
        [engine, "inspect", "--format", "{{.State.ExitCode}}", name],
        capture_output=True, text=True, timeout=60, check=True,
    ).stdout.strip()  # fmt: skip
    assert code == "0", code
