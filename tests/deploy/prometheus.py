"""A real Prometheus on loopback (Debian's ``prometheus`` binary) with the shipped config and
rule files, its scrape targets rewritten to test servers."""

from __future__ import annotations

import shutil
import subprocess
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import yaml
from server_harness import free_port

from .processes import stop_process, wait_http_ok
from .shipped import PROMETHEUS_CONFIG, PROMETHEUS_DIR


@dataclass
class Prometheus:
    """A real Prometheus on loopback, scraping one test server."""

    process: subprocess.Popen[bytes]
    port: int
    config_path: Path
    log_path: Path

    @property
    def base_url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def api(self, path: str, **params: str) -> Any:
        response = httpx.get(
            f"{self.base_url}/api/v1/{path}", params=params, timeout=10.0, trust_env=False
        )
        body = response.json()
        if response.status_code != 200 or body.get("status") != "success":
            raise PromQLError(f"{path} {params}: {response.status_code} {body}")
        return body["data"]

    def query(self, expr: str) -> list[dict[str, Any]]:
        """An instant query: the result vector (an error raises :class:`PromQLError`)."""
        data = self.api("query", query=expr)
        result = data["result"]
        if data["resultType"] == "scalar":
            return [{"metric": {}, "value": result}]
        if data["resultType"] != "vector":
            raise PromQLError(f"{expr}: a {data['resultType']}, not an instant vector")
        return result

    def log(self) -> str:
        try:
            return self.log_path.read_text(errors="replace")
        except OSError:
            return ""


class PromQLError(AssertionError):
    pass


def prometheus_config_for(targets: Sequence[str], workdir: Path, interval: str = "1s") -> Path:
    """The shipped prometheus.yml with its scrape targets replaced by ``targets`` and the
    scrape and evaluation intervals shortened, beside a copy of the shipped rule files."""
    config = yaml.safe_load(PROMETHEUS_CONFIG.read_text())
    workdir.mkdir(parents=True, exist_ok=True)
    for rule_file in config.get("rule_files", []):
        shutil.copy(PROMETHEUS_DIR / rule_file, workdir / rule_file)
    config["global"]["scrape_interval"] = interval
    config["global"]["evaluation_interval"] = interval
    (job,) = [job for job in config["scrape_configs"] if job["job_name"] == "geco-serve"]
    (static,) = job["static_configs"]
    static["targets"] = list(targets)
    path = workdir / "prometheus.yml"
    path.write_text(yaml.safe_dump(config, sort_keys=False))
    return path


def start_prometheus(binary: str, config_path: Path, workdir: Path) -> Prometheus:
    for attempt in range(3):
        port = free_port()
        log_path = workdir / f"prometheus-{port}.log"
        with open(log_path, "wb") as log:
            process = subprocess.Popen(
                [
                    binary,
                    f"--config.file={config_path}",
                    f"--storage.tsdb.path={workdir / f'tsdb-{port}'}",
                    f"--web.listen-address=127.0.0.1:{port}",
                    "--storage.tsdb.retention.time=1h",
                    "--log.level=warn",
                ],
                cwd=workdir,
                stdin=subprocess.DEVNULL,
                stdout=log,
                stderr=subprocess.STDOUT,
            )
        prometheus = Prometheus(process, port, config_path, log_path)
        try:
            wait_http_ok(f"{prometheus.base_url}/-/ready", 30.0, process)
            return prometheus
        except (RuntimeError, TimeoutError) as exc:
            stop_process(process, 5)
            if "address already in use" not in prometheus.log().lower() or attempt == 2:
                raise RuntimeError(
                    f"prometheus did not start: {exc}\n{prometheus.log()[-3000:]}"
                ) from exc
    raise AssertionError("unreachable")
