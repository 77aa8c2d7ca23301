"""Deployment fixtures: one REAL server (``python -m geco_server.main`` serving a tmp copy of
``models/`` on free loopback ports), the traffic sent to it, and a REAL Prometheus (Debian's
``prometheus``, which ``.ci/run`` installs) scraping it with the shipped config and rules.

The server and Prometheus are session-scoped and stopped at the end; every wait is bounded.
"""

from __future__ import annotations

import shutil
from collections.abc import Iterator
from pathlib import Path

import pytest

from .containers import BuiltImage, build_image, engine
from .processes import STOP_TIMEOUT_S, Server, dead_target, start_server, stop_process
from .prometheus import Prometheus, prometheus_config_for, start_prometheus
from .shipped import ROOT
from .traffic import Traffic, send_traffic


@pytest.fixture(scope="session")
def model_repository(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A tmp copy of the shipped model repository ``models/`` (what the image bundles)."""
    repo = tmp_path_factory.mktemp("deploy") / "models"
    shutil.copytree(ROOT / "models", repo, ignore=shutil.ignore_patterns("train_state"))
    return repo


@pytest.fixture(scope="session")
def server(model_repository: Path, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    srv = start_server(model_repository, tmp_path_factory.mktemp("deploy-server"))
    try:
        yield srv
    finally:
        srv.stop(STOP_TIMEOUT_S)


@pytest.fixture(scope="session")
def prometheus_binary() -> str:
    binary = shutil.which("prometheus")
    if binary is None:
        pytest.skip("no `prometheus` binary (Debian's package; .ci/run installs it)")
    return binary


@pytest.fixture(scope="session")
def promtool() -> str:
    binary = shutil.which("promtool")
    if binary is None:
        pytest.skip("no `promtool` binary (Debian's prometheus package; .ci/run installs it)")
    return binary


@pytest.fixture(scope="session")
def prometheus(
    prometheus_binary: str, server: Server, tmp_path_factory: pytest.TempPathFactory
) -> Iterator[Prometheus]:
    """Prometheus with the shipped config and rule files, its geco-serve job scraping the test
    server and a second, dead target (a free loopback port nothing listens on) that the
    GecoServerDown alert must see."""
    workdir = tmp_path_factory.mktemp("prometheus")
    targets = [f"127.0.0.1:{server.http_port}", dead_target()]
    config = prometheus_config_for(targets, workdir)
    prom = start_prometheus(prometheus_binary, config, workdir)
    try:
        yield prom
    finally:
        stop_process(prom.process, 15)


@pytest.fixture(scope="session")
def traffic(server: Server, prometheus: Prometheus) -> Traffic:
    """Requests over HTTP, WebSocket and the OIP REST API, in two rounds a few scrapes apart
    (so every rate() has a before and an after), waited on until Prometheus has scraped all."""
    return send_traffic(server, prometheus)


# --- the image and its containers (tests/deploy/test_container.py, test_compose.py) ---------


@pytest.fixture(scope="session")
def container_engine():  # type: ignore[no-untyped-def]
    """Docker where its daemon answers, else podman (.ci/run installs podman and runc)."""
    found = engine()
    if found is None:
        pytest.skip(
            "no container engine answers here (`docker info` and `podman info` fail): "
            "install podman and runc (apt-get install podman runc; .ci/run does)"
        )
    return found


@pytest.fixture(scope="session")
def image(container_engine, tmp_path_factory: pytest.TempPathFactory) -> BuiltImage:  # type: ignore[no-untyped-def]
    """The image ``make image`` builds, built once per session (then from the layer cache)."""
    log = tmp_path_factory.mktemp("image") / "build.log"
    built = build_image(container_engine, log)
    print(
        f"image {built.tag}: {built.size_bytes / 1e9:.2f} GB, make image took {built.build_s:.0f} s"
    )
    return built
