"""``podman kube play`` of deploy/k8s/overlays/podman: the manifests as a real pod on loopback.

The overlay is rendered with ``kustomize.py`` (as ``kubectl kustomize`` renders it), its host
ports moved to free loopback ports, and played with this machine's podman settings: runc and
the ulimits ``engine.py`` gives ``run``, here through a ``containers.conf`` of the run's own
(``kube play`` takes no ``--ulimit``).

Stopping is two steps, as a kubelet's: ``podman pod stop -t <terminationGracePeriodSeconds>``
(SIGTERM, the grace, then SIGKILL), then ``podman kube down`` (removal). podman 4.3's
``kube down`` alone SIGKILLs a running pod at once (exit 137, no SIGTERM: measured here).
"""

from __future__ import annotations

import base64
import json
import os
import shutil
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml
from server_harness import free_ports

from .kustomize import pod_containers, render_kustomization
from .shipped import K8S

OVERLAY = K8S / "overlays" / "podman"
#: The Secret the Deployment's volume names.
SECRET = "geco-serve-api-keys"


def rendered_overlay() -> list[dict[str, Any]]:
    return render_kustomization(OVERLAY)


def deployment_of(docs: list[dict[str, Any]]) -> dict[str, Any]:
    (deployment,) = [d for d in docs if d["kind"] == "Deployment"]
    return deployment


@dataclass
class KubePlay:
    """The played manifests: their file, the host ports, podman's settings for the run."""

    engine: Any  # deploy/image/engine.py's Engine (podman)
    workdir: Path
    manifest: Path
    docs: list[dict[str, Any]]
    http_port: int
    grpc_port: int
    env: dict[str, str]

    @property
    def base_url(self) -> str:
        return f"http://127.0.0.1:{self.http_port}"

    def podman(self, *args: str, timeout: float = 120) -> subprocess.CompletedProcess[str]:
        return subprocess.run(
            self.engine.cmd(*args), capture_output=True, text=True, timeout=timeout,
            env=self.env, stdin=subprocess.DEVNULL, check=False,
        )  # fmt: skip

    def container(self) -> str:
        """The server container's name (podman names it ``<pod>-<container>``)."""
        (container,) = pod_containers(deployment_of(self.docs))
        return f"{self.pod}-{container['name']}"

    @property
    def pod(self) -> str:
        """The pod's name (podman 4.3 names a Deployment's pod ``<name>-pod-0``)."""
        return f"{deployment_of(self.docs)['metadata']['name']}-pod-0"

    @property
    def grace_s(self) -> int:
        return int(deployment_of(self.docs)["spec"]["template"]["spec"]
                   ["terminationGracePeriodSeconds"])  # fmt: skip

    def exit_code(self, container: str) -> int:
        done = self.podman("inspect", "--format", "{{.State.ExitCode}}", container)
        return int(done.stdout.strip())


def prepare(engine: Any, workdir: Path, api_key: str) -> KubePlay:
    """The manifest file on free host ports, the Secret, and podman's settings."""
    docs = rendered_overlay()
    http_port, grpc_port = free_ports(2)
    (container,) = pod_containers(deployment_of(docs))
    for port in container["ports"]:
        port["hostPort"] = {8000: http_port, 8001: grpc_port}[port["containerPort"]]
    manifest = workdir / "geco-serve.yaml"
    manifest.write_text(yaml.safe_dump_all(docs, sort_keys=False))
    limits = [v for flag, v in zip(engine.run_flags[::2], engine.run_flags[1::2], strict=True)
              if flag == "--ulimit"]  # fmt: skip
    conf = workdir / "containers.conf"
    conf.write_text(
        "[containers]\n"
        f"default_ulimits = {json.dumps(limits)}\n"
        "[engine]\n" + ('runtime = "runc"\n' if shutil.which("runc") else "")
    )
    env = {**os.environ, "CONTAINERS_CONF": str(conf)}
    play = KubePlay(engine, workdir, manifest, docs, http_port, grpc_port, env)
    secret = {
        "apiVersion": "v1",
        "kind": "Secret",
        "metadata": {"name": SECRET},
        "data": {"keys": base64.b64encode(f"{api_key}\n".encode()).decode()},
    }
    secret_file = workdir / "secret.yaml"
    secret_file.write_text(yaml.safe_dump(secret))
    play.podman("secret", "rm", SECRET)
    created = play.podman("secret", "create", SECRET, str(secret_file))
    if created.returncode != 0:
        raise AssertionError(f"podman secret create: {created.stderr}")
    return play


def play_up(play: KubePlay) -> float:
    """``kube play`` (replacing a pod left from an earlier run); the seconds it took."""
    started = time.monotonic()
    done = play.podman("kube", "play", "--replace", str(play.manifest), timeout=300)
    if done.returncode != 0:
        raise AssertionError(f"podman kube play exited {done.returncode}: {done.stderr[-3000:]}")
    return time.monotonic() - started


def stop_pod(play: KubePlay) -> tuple[int, float, str]:
    """``pod stop -t <terminationGracePeriodSeconds>``: its exit code, seconds, output."""
    started = time.monotonic()
    done = play.podman("pod", "stop", "-t", str(play.grace_s), play.pod, timeout=play.grace_s + 60)
    return done.returncode, time.monotonic() - started, done.stdout + done.stderr


def play_down(play: KubePlay, timeout_s: float = 120) -> tuple[int, str]:
    """``kube down``: its exit code and output."""
    done = play.podman("kube", "down", str(play.manifest), timeout=timeout_s)
    return done.returncode, done.stdout + done.stderr


def clean_up(play: KubePlay) -> None:
    play.podman("kube", "down", str(play.manifest))
    play.podman("secret", "rm", SECRET)
