"""The image, built and run for real (podman or Docker; .ci/run installs podman and runc).

The image is built once per session with ``make image``'s own command (``containers.py``)
and every container runs as the Kubernetes manifest runs it: a read-only root filesystem
(readOnlyRootFilesystem) with a tmpfs on /tmp (its emptyDir), the image's own non-root user,
ports published on 127.0.0.1 only. The stock openpi client and geco_client over gRPC get
actions, the image's HEALTHCHECK passes, ``stop`` lets in-flight requests finish and exits 0
within its grace period, and an API key file mounted from a secret refuses callers without
the key.
"""

from __future__ import annotations

import threading
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx
import numpy as np
import pytest
from server_harness import metric_value
from waiting import Unmet, wait_for

import geco_client
from geco.toy import PROMPT_KEY, STATE_KEY, label_state

from .containers import BUILD_TIMEOUT_S, STOP_GRACE_S, BuiltImage, Container
from .processes import grpc_health
from .shipped import MODEL

pytestmark = [
    pytest.mark.image,
    pytest.mark.slow,
    # the stock openpi client connects with websockets' deprecated non-context-manager form
    pytest.mark.filterwarnings("ignore:connect\\(\\) must be used:DeprecationWarning"),
]
#: Any of these tests may be the one that builds the image (the session fixture).
TIMEOUT_S = int(BUILD_TIMEOUT_S) + 180
API_KEY = "test-key-8c1f0e"
#: Steps of a request that keeps the worker busy for a while (tolerance 0: never converges).
LONG_STEPS = 20000


def _obs(label: int = 0, **extra: object) -> dict[str, object]:
    state = label_state(label % 3, 3).astype(np.float32)
    return {STATE_KEY: state, PROMPT_KEY: f"go to target {label % 3}", **extra}


def _json_obs(label: int = 0, **extra: object) -> dict[str, object]:
    return {**_obs(label), STATE_KEY: label_state(label % 3, 3).tolist(), **extra}


@pytest.fixture(scope="module")
def container(image: BuiltImage) -> Iterator[Container]:
    started = Container.start(image.engine, image.tag)
    try:
        yield started.wait_ready()
    finally:
        started.remove()


@pytest.mark.timeout(TIMEOUT_S)
def test_image_is_built_small_and_configured(image: BuiltImage) -> None:
    engine = image.engine
    assert image.size_bytes < 2e9, f"{image.size_bytes / 1e9:.2f} GB"
    user = engine.image_config(image.tag, "{{.Config.User}}").strip()
    assert user == "10001:10001"
    assert "HEALTHCHECK is not supported" not in image.log  # podman's OCI format drops it
    health = engine.image_config(image.tag, "{{json .Config.Healthcheck}}")
    assert "healthcheck.py" in health, health
    # the build mounted the host's pip settings only into its install stages
    listing = engine.run(
        "run", "--rm", *engine.run_flags, "--entrypoint", "python", image.tag, "-c",
        "import os; print([p for p in ('/etc/pip.conf', '/opt/wheels', '/etc/xdg/pip') "
        "if os.path.exists(p)])",
    ).stdout  # fmt: skip
    assert listing.strip() == "[]", listing


@pytest.mark.timeout(TIMEOUT_S)
def test_read_only_container_serves_every_client(container: Container) -> None:
    """/readyz, the stock openpi client over WebSocket, geco_client over gRPC and HTTP."""
    from openpi_client.websocket_client_policy import WebsocketClientPolicy

    assert httpx.get(f"{container.base_url}/readyz", trust_env=False, timeout=10).status_code == 200
    stock = WebsocketClientPolicy(f"{container.ws_url}/ws/{MODEL}")
    try:
        reply = stock.infer(_obs(0))
    finally:
        stock._ws.close()
    assert np.asarray(reply["actions"]).ndim == 2 and np.isfinite(reply["actions"]).all()

    for url in (
        f"grpc://127.0.0.1:{container.grpc_port}",
        f"http://127.0.0.1:{container.http_port}",
    ):
        policy = geco_client.connect(url, model=MODEL, timeout=30, connect_timeout=30)
        try:
            out = policy.infer(_obs(1))
        finally:
            policy.close()
        assert out["model"] == MODEL and out["actions"].ndim == 2, url
    assert grpc_health(container.grpc_port) == "SERVING"


@pytest.mark.timeout(TIMEOUT_S)
def test_health_check_passes_and_runs_as_non_root(container: Container) -> None:
    assert container.healthcheck() == 0, container.logs()[-2000:]
    assert container.process_uid() == 10001
    # nothing writable but the tmpfs: the root filesystem is read-only
    probe = container.engine.run(
        "exec", container.name, "python", "-c",
        "import os, tempfile\n"
        "try:\n    open('/srv/geco/x', 'w')\nexcept OSError as e:\n    print(e.errno)\n"
        "tempfile.NamedTemporaryFile(dir='/tmp')\nprint(os.getuid())",
    ).stdout.split()  # fmt: skip
    assert probe == ["30", "10001"], probe  # EROFS, then the uid


@pytest.mark.timeout(TIMEOUT_S)
def test_stop_lets_in_flight_requests_finish_and_exits_0(image: BuiltImage) -> None:
    container = Container.start(image.engine, image.tag, "--max-steps-limit", str(LONG_STEPS))
    try:
        container.wait_ready()
        clients = 4
        before = metric_value(container.metrics_text(), "geco_nfe_count", model=MODEL, default=0)
        steps_before = metric_value(
            container.metrics_text(), "geco_batch_size_count", model=MODEL, default=0
        )

        def long_call(i: int) -> int:
            body = _json_obs(i, max_steps=LONG_STEPS, tolerance=0.0, seed=i)
            with httpx.Client(base_url=container.base_url, timeout=120, trust_env=False) as c:
                return c.post(f"/v1/models/{MODEL}/infer", json=body).status_code

        with ThreadPoolExecutor(clients) as pool:
            futures = [pool.submit(long_call, i) for i in range(clients)]

            def computing() -> bool | Unmet:
                text = container.metrics_text()
                steps = metric_value(text, "geco_batch_size_count", model=MODEL, default=0)
                answered = metric_value(text, "geco_nfe_count", model=MODEL, default=0)
                if answered != before:
                    raise AssertionError("answered before the stop: LONG_STEPS too short here")
                return steps > steps_before or Unmet(f"{steps} steps")

            wait_for(computing, 30, "the long requests to be computing")
            code, took = container.stop(STOP_GRACE_S)
            statuses = [f.result(timeout=60) for f in futures]
        logs = container.logs()
        assert statuses == [200] * clients, (statuses, logs[-3000:])
        assert code == 0, logs[-3000:]
        assert took < STOP_GRACE_S, took  # drained, not killed at the end of the grace
        assert "draining in-flight requests" in logs
    finally:
        container.remove()


@pytest.mark.timeout(TIMEOUT_S)
def test_api_key_file_from_a_secret_refuses_unauthenticated_calls(
    image: BuiltImage, tmp_path: Path
) -> None:
    engine = image.engine
    keys = tmp_path / "keys"
    keys.write_text(f"{API_KEY}\n")
    keys.chmod(0o644)
    secret = f"geco-test-keys-{threading.get_ident()}"
    target = "/run/secrets/geco-api-keys"
    if engine.is_podman:  # a real secret (podman's file driver), as Kubernetes mounts one
        engine.run("secret", "rm", secret, check=False)
        engine.run("secret", "create", secret, str(keys))
        # With --read-only, runc cannot make the secret's mount point in the image's /run:
        # a tmpfs for the secrets folder first (Kubernetes' secret volume is one too).
        mount = [
            "--tmpfs", "/run/secrets:rw,size=1m",
            "--secret", f"{secret},target={target.rsplit('/', 1)[1]},mode=0444",
        ]  # fmt: skip
    else:  # plain Docker has secrets only in swarm: a read-only bind mount stands in
        mount = ["-v", f"{keys}:{target}:ro"]
    container = Container.start(engine, image.tag, "--api-key-file", target, extra=mount)
    try:
        container.wait_ready()  # probes need no key
        body = _json_obs(0)
        with httpx.Client(base_url=container.base_url, timeout=30, trust_env=False) as client:
            assert client.post(f"/v1/models/{MODEL}/infer", json=body).status_code == 401
            wrong = {"Authorization": "Api-Key nope"}
            assert (
                client.post(f"/v1/models/{MODEL}/infer", json=body, headers=wrong).status_code
                == 401
            )
            right = {"Authorization": f"Api-Key {API_KEY}"}
            assert (
                client.post(f"/v1/models/{MODEL}/infer", json=body, headers=right).status_code
                == 200
            )
        for url in (f"grpc://127.0.0.1:{container.grpc_port}", container.ws_url):
            with pytest.raises(geco_client.errors.ClientError) as refused:
                geco_client.connect(url, model=MODEL, timeout=10, connect_timeout=5)
            assert refused.value.code == "UNAUTHENTICATED", (url, refused.value)
            policy = geco_client.connect(
                url, api_key=API_KEY, model=MODEL, timeout=30, connect_timeout=30
            )
            try:
                assert policy.infer(_obs(2))["model"] == MODEL
            finally:
                policy.close()
    finally:
        container.remove()
        if engine.is_podman:
            engine.run("secret", "rm", secret, check=False)
