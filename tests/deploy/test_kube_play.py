"""deploy/k8s run for real: ``podman kube play`` of the podman overlay (the CPU deployment,
one pod) from the image ``make image`` builds, then ``podman kube down``.

The pod is ready within :data:`READY_BUDGET_S` of ``kube play``; the manifest's own probes
pass, run as the kubelet would from outside the pod (readiness ``GET /readyz``, the startup
probe's gRPC health) and podman's health check (the liveness probe, which podman runs); the
server answers the stock openpi client, gRPC health and ``/metrics`` through the published
ports, with the API key of the Secret the Deployment mounts; stopped as a kubelet stops it
(``podman pod stop`` with the manifest's grace period) the server is a lame duck, drains and
exits 0 within the grace, and ``kube down`` then removes the pod and exits 0.
What kube play has no kind for (Service, HPA, PDB, ServiceMonitor, PrometheusRule) is
skipped by it and schema-validated in test_kubernetes.py.
"""

from __future__ import annotations

import base64
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest
from waiting import Unmet, wait_for

import geco_client
from geco.toy import PROMPT_KEY, STATE_KEY, label_state

from .containers import BUILD_TIMEOUT_S, BuiltImage
from .kube import KubePlay, clean_up, deployment_of, play_down, play_up, prepare, stop_pod
from .kustomize import pod_containers
from .processes import grpc_health
from .shipped import MODEL

pytestmark = [
    pytest.mark.image,
    pytest.mark.deploy,
    pytest.mark.slow,
    # the stock openpi client connects with websockets' deprecated non-context-manager form
    pytest.mark.filterwarnings("ignore:connect\\(\\) must be used:DeprecationWarning"),
]
TIMEOUT_S = int(BUILD_TIMEOUT_S) + 300
#: The issue's target: ready this soon after ``kube play`` from a cached image.
READY_BUDGET_S = 60.0
API_KEY = "kube-play-key-5d21"


@pytest.fixture
def played(image: BuiltImage, tmp_path: Path) -> Iterator[tuple[KubePlay, float]]:
    if not image.engine.is_podman:
        pytest.skip("kube play is podman's (the engine here is Docker)")
    play = prepare(image.engine, tmp_path, API_KEY)
    try:
        started = time.monotonic()
        play_up(play)
        with httpx.Client(timeout=2.0, trust_env=False) as client:

            def ready() -> bool | Unmet:
                state = play.podman("pod", "inspect", "--format", "{{.State}}", play.pod)
                if state.stdout.strip() not in ("Created", "Running", "Degraded"):
                    logs = play.podman("logs", play.container())
                    raise AssertionError(f"the pod is {state.stdout}{state.stderr}: {logs.stdout}")
                answer = client.get(f"{play.base_url}/readyz")
                return answer.status_code == 200 or Unmet(f"/readyz {answer.status_code}")

            wait_for(ready, 120, "the pod's /readyz 200", interval_s=0.1, ignore=(httpx.HTTPError,))
        yield play, time.monotonic() - started
    finally:
        clean_up(play)


def _obs(label: int) -> dict[str, object]:
    return {
        STATE_KEY: label_state(label % 3, 3).astype(np.float32),
        PROMPT_KEY: f"go to target {label % 3}",
    }


def _mounted_key(play: KubePlay, container: str) -> str:
    """The key file the Secret's volume put in the pod: the key, or (podman 4.3 writes a
    Secret volume's values base64-encoded) its base64 text, which is then the key served."""
    done = play.podman("exec", container, "cat", "/etc/geco/api-keys/keys")
    assert done.returncode == 0, done.stderr
    mounted = done.stdout.strip()
    assert mounted in (API_KEY, base64.b64encode(f"{API_KEY}\n".encode()).decode()), mounted
    return mounted


@pytest.mark.timeout(TIMEOUT_S)
def test_kube_play_serves_through_the_published_ports_then_drains_and_goes_down(
    played: tuple[KubePlay, float],
) -> None:
    from openpi_client.websocket_client_policy import WebsocketClientPolicy

    play, ready_s = played
    print(f"kube play → /readyz 200 in {ready_s:.1f} s")
    assert ready_s <= READY_BUDGET_S, ready_s
    (spec,) = pod_containers(deployment_of(play.docs))
    container = play.container()

    # The manifest's probes, as the kubelet runs them (ports by name, through the host ports).
    host_port = {"http": play.http_port, 8000: play.http_port, 8001: play.grpc_port}
    with httpx.Client(timeout=5, trust_env=False) as client:
        readiness = spec["readinessProbe"]["httpGet"]
        url = f"http://127.0.0.1:{host_port[readiness['port']]}{readiness['path']}"
        assert client.get(url).status_code == 200
        assert grpc_health(host_port[spec["startupProbe"]["grpc"]["port"]]) == "SERVING"
        # liveness: podman's health check is the overlay's exec of the probe
        health = play.podman("healthcheck", "run", container)
        assert health.returncode == 0, (health.stdout, health.stderr)

        # the Secret's key guards the data plane; probes and /metrics stay open
        key = _mounted_key(play, container)
        body = {STATE_KEY: label_state(0, 3).tolist(), PROMPT_KEY: "go to target 0"}
        infer = f"{play.base_url}/v1/models/{MODEL}/infer"
        assert client.post(infer, json=body).status_code == 401
        right = {"Authorization": f"Api-Key {key}"}
        assert client.post(infer, json=body, headers=right).status_code == 200
        metrics = client.get(f"{play.base_url}/metrics")
        assert metrics.status_code == 200 and "geco_requests_total" in metrics.text

    stock = WebsocketClientPolicy(f"ws://127.0.0.1:{play.http_port}/ws/{MODEL}", api_key=key)
    try:
        reply = stock.infer(_obs(1))
    finally:
        stock._ws.close()
    assert np.asarray(reply["actions"]).ndim == 2 and np.isfinite(reply["actions"]).all()
    policy = geco_client.connect(
        f"grpc://127.0.0.1:{play.grpc_port}", api_key=key, model=MODEL, timeout=30
    )
    try:
        assert policy.infer(_obs(2))["model"] == MODEL
    finally:
        policy.close()

    # the kubelet's stop: SIGTERM, the lame duck and the drain, exit 0 within the grace;
    # then kube down removes the pod (podman 4.3's kube down alone SIGKILLs it)
    code, took, output = stop_pod(play)
    logs = play.podman("logs", container)
    log = logs.stdout + logs.stderr
    print(f"pod stop (lame duck + drain) in {took:.1f} s")
    assert code == 0, output
    assert took < play.grace_s, (took, log[-3000:])  # drained, not killed at the end
    assert play.exit_code(container) == 0, log[-3000:]
    for line in ("lame duck for", "draining in-flight requests", '"stopped"'):
        assert line in log, (line, log[-3000:])
    down, output = play_down(play)
    assert down == 0, output
    assert play.podman("pod", "exists", play.pod).returncode == 1  # gone
