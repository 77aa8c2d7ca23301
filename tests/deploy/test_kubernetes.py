"""deploy/k8s and deploy/kserve: schemas, kustomize rendering, and every probe, port and path
the manifests name checked against the running server.

Native kinds validate against the Kubernetes JSON schemas that ``kubernetes-validate`` ships
(strict: unknown fields fail), at the oldest Kubernetes the manifests support (1.30) and
at the newest the package knows. The custom resources
(ServiceMonitor, PrometheusRule, InferenceService) have no schema there: their embedded pod
specs validate against the core schemas and the rest is checked field by field here.
Overlays are rendered with ``kubectl kustomize`` where kubectl exists (it does on these
machines) and always with the small renderer in ``kustomize.py``; both must agree.
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import socket
import subprocess
import sys
from collections.abc import Iterator, Mapping
from functools import cache
from typing import Any

import httpx
import jsonschema
import kubernetes_validate
import pytest
import yaml
from kubernetes_validate import utils as kv_utils
from referencing import Registry, Resource

from geco_server.runtime.settings import ServerSettings, settings_from

from .kustomize import by_kind_and_name, kubectl_kustomize, render_kustomization
from .processes import Server, grpc_health
from .promql import metric_families, metric_names, series_names
from .shipped import (
    GRPC_PORT,
    HEALTHCHECK_SCRIPT,
    HTTP_PORT,
    K8S_BASE,
    K8S_OVERLAYS,
    KSERVE,
    PROMETHEUS_DIR,
    load_yaml_documents,
)

KUBERNETES_VERSIONS = ("1.30.0", kv_utils.latest_version())
CUSTOM_KINDS = {
    ("monitoring.coreos.com/v1", "ServiceMonitor"),
    ("monitoring.coreos.com/v1", "PrometheusRule"),
    ("serving.kserve.io/v1beta1", "InferenceService"),
}
#: Fields of a KServe component (v1beta1 ComponentExtensionSpec and PredictorSpec) beside
#: the inlined PodSpec.
KSERVE_PREDICTOR_FIELDS = {
    "minReplicas", "maxReplicas", "scaleTarget", "scaleMetric", "scaleMetricType",
    "containerConcurrency", "timeout", "canaryTrafficPercent", "logger", "batcher",
    "labels", "annotations", "deploymentStrategy", "autoScaling", "model", "workerSpec",
}  # fmt: skip
#: Seconds the pod gets after the drain before SIGKILL (deployment.yaml's comment).
STOP_MARGIN_S = 5
DNS_LABEL = re.compile(r"[a-z]([-a-z0-9]*[a-z0-9])?")


def _settings_of(env: Mapping[str, str]) -> ServerSettings:
    """The settings a server started with ``env`` runs with (a bad value raises)."""
    return settings_from(argparse.Namespace(), environ=dict(env))


def _geco_keys() -> set[str]:
    return {"GECO_" + name.upper() for name in ServerSettings.model_fields}


@cache
def rendered() -> dict[str, list[dict[str, Any]]]:
    """base, cpu and gpu rendered: with kubectl kustomize where present, else the renderer."""
    kubectl = shutil.which("kubectl")
    out = {}
    for name, folder in {"base": K8S_BASE, **K8S_OVERLAYS}.items():
        out[name] = kubectl_kustomize(folder, kubectl) if kubectl else render_kustomization(folder)
    return out


def _kserve_docs() -> list[dict[str, Any]]:
    return [doc for path in KSERVE for doc in load_yaml_documents(path)]


def _one(docs: list[dict[str, Any]], kind: str, name: str | None = None) -> dict[str, Any]:
    found = [
        d for d in docs if d["kind"] == kind and (name is None or d["metadata"]["name"] == name)
    ]
    assert len(found) == 1, (kind, name, [d["metadata"]["name"] for d in found])
    return found[0]


def _validate_schema(obj: Any, schema_name: str, version: str) -> None:
    """``obj`` against one of kubernetes-validate's strict schemas (``container-v1``, …)."""
    folder = f"kubernetes-json-schema/v{version}-local-strict"
    schema = kv_utils.schema_contents(f"{folder}/{schema_name}.json", version)
    definitions = kv_utils.schema_contents(f"{folder}/_definitions.json", version)
    registry = Resource.from_contents(definitions) @ (Resource.from_contents(schema) @ Registry())
    jsonschema.Draft202012Validator(schema, registry=registry).validate(obj)


def _validate(doc: dict[str, Any]) -> None:
    if (doc["apiVersion"], doc["kind"]) in CUSTOM_KINDS:
        _check_custom(doc)
        return
    for version in KUBERNETES_VERSIONS:
        kubernetes_validate.validate(doc, version, strict=True)


# --- schema validation -------------------------------------------------------------------------


def test_base_files_validate() -> None:
    kustomization = yaml.safe_load((K8S_BASE / "kustomization.yaml").read_text())
    kinds = set()
    for resource in kustomization["resources"]:
        for doc in load_yaml_documents(K8S_BASE / resource):
            _validate(doc)
            kinds.add(doc["kind"])
    assert {
        "Deployment", "Service", "HorizontalPodAutoscaler", "PodDisruptionBudget",
        "ServiceMonitor", "PrometheusRule", "ConfigMap",
    } <= kinds  # fmt: skip


@pytest.mark.parametrize("overlay", ["base", *K8S_OVERLAYS])
def test_rendered_manifests_validate(overlay: str) -> None:
    docs = rendered()[overlay]
    by_kind_and_name(docs)  # no duplicates
    for doc in docs:
        _validate(doc)


def test_kustomize_renderer_matches_kubectl() -> None:
    kubectl = shutil.which("kubectl")
    if kubectl is None:
        pytest.skip("no kubectl here: the overlays are rendered by the test's own renderer only")
    for folder in (K8S_BASE, *K8S_OVERLAYS.values()):
        ours = by_kind_and_name(render_kustomization(folder))
        theirs = by_kind_and_name(kubectl_kustomize(folder, kubectl))
        assert ours == theirs, folder


def test_overlays_differ_where_they_should() -> None:
    cpu, gpu = rendered()["cpu"], rendered()["gpu"]
    (cpu_container,) = _one(cpu, "Deployment")["spec"]["template"]["spec"]["containers"]
    (gpu_container,) = _one(gpu, "Deployment")["spec"]["template"]["spec"]["containers"]
    assert cpu_container["image"].endswith(":0.1.0")
    assert gpu_container["image"].endswith(":0.1.0-cuda")
    assert "nvidia.com/gpu" not in cpu_container["resources"].get("limits", {})
    assert gpu_container["resources"]["limits"]["nvidia.com/gpu"] == 1
    assert _settings_of(_one(gpu, "ConfigMap")["data"]).device == "cuda"
    assert _settings_of(_one(cpu, "ConfigMap")["data"]).device == "cpu"
    gpu_pod = _one(gpu, "Deployment")["spec"]["template"]["spec"]
    assert any(t["key"] == "nvidia.com/gpu" for t in gpu_pod["tolerations"])


# --- custom resources, checked by hand ----------------------------------------------------------


def _check_custom(doc: dict[str, Any]) -> None:
    assert set(doc) == {"apiVersion", "kind", "metadata", "spec"}, doc["kind"]
    assert DNS_LABEL.fullmatch(doc["metadata"]["name"]), doc["metadata"]["name"]
    _validate_schema(doc["metadata"], "objectmeta-meta-v1", KUBERNETES_VERSIONS[-1])
    spec = doc["spec"]
    if doc["kind"] == "ServiceMonitor":
        assert set(spec) <= {"selector", "endpoints", "namespaceSelector", "jobLabel"}
        _validate_schema(spec["selector"], "labelselector-meta-v1", KUBERNETES_VERSIONS[-1])
        for endpoint in spec["endpoints"]:
            assert set(endpoint) <= {"port", "path", "interval", "scrapeTimeout", "scheme"}
            assert isinstance(endpoint["port"], str) and endpoint["path"].startswith("/")
            for key in ("interval", "scrapeTimeout"):
                assert re.fullmatch(r"\d+(ms|s|m|h)", endpoint.get(key, "1s")), endpoint
    elif doc["kind"] == "PrometheusRule":
        assert set(spec) == {"groups"}
        for group in spec["groups"]:
            assert set(group) <= {"name", "interval", "rules"}
            for rule in group["rules"]:
                assert ("alert" in rule) != ("record" in rule), rule
                assert set(rule) <= {"alert", "record", "expr", "for", "labels", "annotations"}
    elif doc["kind"] == "InferenceService":
        assert set(spec) == {"predictor"}, spec.keys()
        predictor = spec["predictor"]
        pod = {k: v for k, v in predictor.items() if k not in KSERVE_PREDICTOR_FIELDS}
        for version in KUBERNETES_VERSIONS:
            _validate_schema(pod, "podspec-v1", version)
        (container,) = predictor["containers"]
        assert container["name"] == "kserve-container"  # KServe's name for the predictor
        (port,) = container["ports"]  # Knative routes to exactly one port
        assert port["name"] in ("http1", "h2c"), port
        assert predictor.get("minReplicas", 1) <= predictor.get("maxReplicas", 1)


def test_prometheusrule_carries_the_shipped_rules() -> None:
    rule = _one(load_yaml_documents(K8S_BASE / "prometheusrule.yaml"), "PrometheusRule")
    shipped = yaml.safe_load((PROMETHEUS_DIR / "alerts.yml").read_text())["groups"]
    assert rule["spec"]["groups"] == shipped, "regenerate prometheusrule.yaml from alerts.yml"


def test_servicemonitor_selects_the_server_service() -> None:
    docs = rendered()["base"]
    monitor = _one(docs, "ServiceMonitor")
    wanted = monitor["spec"]["selector"]["matchLabels"]
    services = [
        d for d in docs
        if d["kind"] == "Service" and wanted.items() <= d["metadata"]["labels"].items()
    ]  # fmt: skip
    # exactly one: a headless twin selected as well would scrape every pod twice
    assert [s["metadata"]["name"] for s in services] == ["geco-serve"]
    ports = {p["name"] for p in services[0]["spec"]["ports"]}
    for endpoint in monitor["spec"]["endpoints"]:
        assert endpoint["port"] in ports
    # the job label Prometheus Operator gives the series is the Service name: the one the
    # alert rules and the dashboard select
    assert 'job="geco-serve"' in (PROMETHEUS_DIR / "alerts.yml").read_text()


def test_kserve_inference_services_validate() -> None:
    docs = _kserve_docs()
    assert {d["metadata"]["name"] for d in docs} == {"geco-serve", "geco-serve-grpc"}
    deployment_image = _one(rendered()["base"], "Deployment")["spec"]["template"]["spec"][
        "containers"
    ][0]["image"]
    for doc in docs:
        _check_custom(doc)
        (container,) = doc["spec"]["predictor"]["containers"]
        assert container["image"] == deployment_image
        env = {e["name"]: e["value"] for e in container.get("env", [])}
        assert set(env) <= _geco_keys(), set(env) - _geco_keys()
        settings = _settings_of(env)
        assert settings.host == "0.0.0.0"
        (port,) = container["ports"]
        wanted = settings.http_port if port["name"] == "http1" else settings.grpc_port
        assert port["containerPort"] == wanted


# --- settings and the drain ----------------------------------------------------------------------


@pytest.mark.parametrize("overlay", ["base", *K8S_OVERLAYS])
def test_configmap_holds_valid_geco_settings(overlay: str) -> None:
    docs = rendered()[overlay]
    data = _one(docs, "ConfigMap")["data"]
    assert set(data) <= _geco_keys(), set(data) - _geco_keys()
    settings = _settings_of(data)
    assert settings.host == "0.0.0.0"
    pod = _one(docs, "Deployment")["spec"]["template"]["spec"]
    (container,) = pod["containers"]
    refs = [e["configMapRef"]["name"] for e in container["envFrom"]]
    assert refs == [_one(docs, "ConfigMap")["metadata"]["name"]]
    # the API key file lies in the mounted Secret
    mounts = {m["name"]: m["mountPath"] for m in container["volumeMounts"]}
    volumes = {v["name"]: v for v in pod["volumes"]}
    secret_mounts = [mounts[n] for n, v in volumes.items() if "secret" in v]
    assert settings.api_key_file is not None
    assert any(settings.api_key_file.startswith(m.rstrip("/") + "/") for m in secret_mounts)


@pytest.mark.parametrize("overlay", ["base", *K8S_OVERLAYS])
def test_termination_grace_matches_the_drain(overlay: str) -> None:
    docs = rendered()[overlay]
    settings = _settings_of(_one(docs, "ConfigMap")["data"])
    pod = _one(docs, "Deployment")["spec"]["template"]["spec"]
    (container,) = pod["containers"]
    assert "lifecycle" not in container  # the lame duck is the server's own (no preStop)
    wanted = settings.lame_duck_s + settings.shutdown_grace_s + STOP_MARGIN_S
    assert pod["terminationGracePeriodSeconds"] == wanted
    grpc_isvc = _one(_kserve_docs(), "InferenceService", "geco-serve-grpc")
    env = {e["name"]: e["value"] for e in grpc_isvc["spec"]["predictor"]["containers"][0]["env"]}
    assert grpc_isvc["spec"]["predictor"]["terminationGracePeriodSeconds"] >= (
        _settings_of(env).shutdown_grace_s + STOP_MARGIN_S
    )


def test_hpa_pdb_and_service_select_the_deployment() -> None:
    for overlay, docs in rendered().items():
        deployment = _one(docs, "Deployment")
        pod_labels = deployment["spec"]["template"]["metadata"]["labels"]
        assert deployment["spec"]["selector"]["matchLabels"].items() <= pod_labels.items()
        hpa = _one(docs, "HorizontalPodAutoscaler")
        assert hpa["spec"]["scaleTargetRef"] == {
            "apiVersion": "apps/v1", "kind": "Deployment", "name": deployment["metadata"]["name"]
        }  # fmt: skip
        assert 1 <= hpa["spec"]["minReplicas"] <= hpa["spec"]["maxReplicas"], overlay
        pdb = _one(docs, "PodDisruptionBudget")
        assert pdb["spec"]["selector"]["matchLabels"].items() <= pod_labels.items()
        for service in (d for d in docs if d["kind"] == "Service"):
            assert service["spec"]["selector"].items() <= pod_labels.items()


# --- probes, ports and paths against the running server ------------------------------------------


def _containers_with_ports() -> Iterator[tuple[str, dict[str, Any]]]:
    for overlay, docs in rendered().items():
        (container,) = _one(docs, "Deployment")["spec"]["template"]["spec"]["containers"]
        yield f"{overlay} Deployment", container
    for doc in _kserve_docs():
        yield (
            f"InferenceService {doc['metadata']['name']}",
            doc["spec"]["predictor"]["containers"][0],
        )


def _resolve_port(container: dict[str, Any], port: Any) -> int:
    declared = {p["name"]: p["containerPort"] for p in container.get("ports", [])}
    if port is None:  # Knative: the container's one serving port
        (only,) = declared.values()
        return only
    if isinstance(port, str):
        return declared[port]
    return port


@pytest.mark.slow
def test_every_probe_answers_on_the_server(server: Server) -> None:
    checked = []
    with httpx.Client(timeout=5.0, trust_env=False) as client:
        for where, container in _containers_with_ports():
            for kind in ("startupProbe", "readinessProbe", "livenessProbe"):
                probe = container.get(kind)
                if probe is None:
                    continue
                if "httpGet" in probe:
                    action = probe["httpGet"]
                    port = server.port_for(_resolve_port(container, action.get("port")))
                    reply = client.get(f"http://127.0.0.1:{port}{action['path']}")
                    assert reply.status_code == 200, (where, kind, action, reply.text)
                elif "grpc" in probe:
                    action = probe["grpc"]
                    port = server.port_for(_resolve_port(container, action["port"]))
                    assert grpc_health(port, action.get("service", "")) == "SERVING", where
                elif "tcpSocket" in probe:
                    port = server.port_for(_resolve_port(container, probe["tcpSocket"]["port"]))
                    socket.create_connection(("127.0.0.1", port), timeout=5).close()
                elif "exec" in probe:  # the image's script, here on the test server's port
                    image_script = "/usr/local/lib/geco/healthcheck.py"
                    argv = [
                        sys.executable if a == "python" else str(HEALTHCHECK_SCRIPT)
                        if a == image_script else a
                        for a in probe["exec"]["command"]
                    ]  # fmt: skip
                    env = {**os.environ, "GECO_HTTP_PORT": str(server.port_for(HTTP_PORT))}
                    done = subprocess.run(argv, capture_output=True, text=True, timeout=30,
                                          env=env)  # fmt: skip
                    assert done.returncode == 0, (where, kind, argv, done.stderr)
                else:
                    raise AssertionError(f"{where} {kind}: unknown probe {probe}")
                checked.append((where, kind))
    kinds = {kind for _, kind in checked}
    assert kinds == {"startupProbe", "readinessProbe", "livenessProbe"}
    deployment = _one(rendered()["base"], "Deployment")
    (container,) = deployment["spec"]["template"]["spec"]["containers"]
    assert container["readinessProbe"]["httpGet"]["path"] == "/readyz"
    assert container["livenessProbe"]["httpGet"]["path"] == "/healthz"
    assert _resolve_port(container, container["startupProbe"]["grpc"]["port"]) == GRPC_PORT


@pytest.mark.slow
def test_every_service_port_and_metrics_path_exists(server: Server) -> None:
    docs = rendered()["base"]
    (container,) = _one(docs, "Deployment")["spec"]["template"]["spec"]["containers"]
    settings = _settings_of(_one(docs, "ConfigMap")["data"])
    declared = {p["name"]: p["containerPort"] for p in container["ports"]}
    assert declared == {"http": settings.http_port, "grpc": settings.grpc_port}
    assert (settings.http_port, settings.grpc_port) == (HTTP_PORT, GRPC_PORT)
    for service in (d for d in docs if d["kind"] == "Service"):
        for port in service["spec"]["ports"]:
            target = _resolve_port(container, port["targetPort"])
            socket.create_connection(("127.0.0.1", server.port_for(target)), timeout=5).close()
            if target == GRPC_PORT:
                assert port["appProtocol"] in ("grpc", "kubernetes.io/h2c"), port
                assert grpc_health(server.grpc_port) == "SERVING"
    monitor = _one(docs, "ServiceMonitor")
    main = _one(docs, "Service", "geco-serve")
    for endpoint in monitor["spec"]["endpoints"]:
        (port,) = [p for p in main["spec"]["ports"] if p["name"] == endpoint["port"]]
        url = f"http://127.0.0.1:{server.port_for(_resolve_port(container, port['targetPort']))}"
        reply = httpx.get(url + endpoint["path"], timeout=5.0, trust_env=False)
        assert reply.status_code == 200 and "geco_requests_total" in reply.text
    for isvc in _kserve_docs():
        annotations = isvc["metadata"]["annotations"]
        if annotations.get("serving.kserve.io/enable-prometheus-scraping") == "true":
            port = server.port_for(int(annotations["prometheus.kserve.io/port"]))
            reply = httpx.get(
                f"http://127.0.0.1:{port}{annotations['prometheus.kserve.io/path']}",
                timeout=5.0, trust_env=False,
            )  # fmt: skip
            assert reply.status_code == 200


@pytest.mark.slow
def test_hpa_custom_metrics_are_exported(server: Server) -> None:
    known = series_names(metric_families(server.metrics_text()))
    for overlay, docs in rendered().items():
        for metric in _one(docs, "HorizontalPodAutoscaler")["spec"]["metrics"]:
            if metric["type"] == "Pods":
                name = metric["pods"]["metric"]["name"]
                assert metric_names(name) <= known, (overlay, name)


@pytest.mark.parametrize("overlay", ["base", *K8S_OVERLAYS])
def test_rollout_takes_pods_out_of_rotation_before_the_drain(overlay: str) -> None:
    """What benchmarks/rolling taught (tests/deploy/test_rolling.py): a pod leaves the
    endpoints while it is a lame duck (unready, still serving), before the drain makes it
    refuse work; the next old pod goes only once a new one is Ready and has had time to
    reach the proxies."""
    deployment = _one(rendered()[overlay], "Deployment")
    spec = deployment["spec"]
    rolling_update = spec["strategy"]["rollingUpdate"]
    assert spec["strategy"]["type"] == "RollingUpdate"
    assert (rolling_update["maxUnavailable"], rolling_update["maxSurge"]) == (0, 1)
    (container,) = spec["template"]["spec"]["containers"]
    lame_duck_s = _settings_of(_one(rendered()[overlay], "ConfigMap")["data"]).lame_duck_s
    assert lame_duck_s >= 5  # endpoint removal reaches kube-proxy and ingresses in seconds
    assert spec["minReadySeconds"] >= lame_duck_s
    readiness = container["readinessProbe"]
    assert readiness["periodSeconds"] * readiness["failureThreshold"] <= 10
