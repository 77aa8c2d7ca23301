"""What the deployment tests share: the shipped files, a real server and a real Prometheus as
subprocesses on loopback, and small parsers for PromQL, Dockerfiles, ``.dockerignore`` and
kustomize.

No Docker engine or Kubernetes cluster runs here, so the tests check the shipped files by
linting, by schema, and by running outside a container exactly what the container runs.
"""

from __future__ import annotations

import copy
import json
import os
import re
import shlex
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import yaml
from server_harness import ServerFactory, ServerProcess, free_port

ROOT = Path(__file__).resolve().parents[2]
DEPLOY = ROOT / "deploy"
DOCKERFILE = ROOT / "Dockerfile"
DOCKERIGNORE = ROOT / ".dockerignore"
PROMETHEUS_DIR = DEPLOY / "prometheus"
PROMETHEUS_CONFIG = PROMETHEUS_DIR / "prometheus.yml"
DASHBOARD = DEPLOY / "grafana" / "dashboards" / "geco-serve.json"
K8S = DEPLOY / "k8s"
K8S_BASE = K8S / "base"
K8S_OVERLAYS = {"cpu": K8S / "overlays" / "cpu", "gpu": K8S / "overlays" / "gpu"}
KSERVE = sorted((DEPLOY / "kserve").glob("*.yaml"))
COMPOSE = DEPLOY / "compose.yaml"
COMPOSE_GPU = DEPLOY / "compose.gpu.yaml"

MODEL = "toy-multimodal"
#: The ports the shipped files name (Triton's convention); a test server's own free ports
#: stand in for them.
HTTP_PORT, GRPC_PORT = 8000, 8001
READY_TIMEOUT_S = 60.0
STOP_TIMEOUT_S = 45.0


def dead_target() -> str:
    """A loopback address nothing listens on (a port just freed; nobody binds it again soon)."""
    return f"127.0.0.1:{free_port()}"


def load_yaml_documents(path: Path) -> list[dict[str, Any]]:
    return [doc for doc in yaml.safe_load_all(path.read_text()) if doc]


def wait_http_ok(
    url: str, timeout_s: float, process: subprocess.Popen[bytes] | None = None
) -> None:
    """Poll ``url`` until it answers 200; fail early if ``process`` exits."""
    deadline = time.monotonic() + timeout_s
    last = "no answer"
    with httpx.Client(timeout=2.0, trust_env=False) as client:
        while time.monotonic() < deadline:
            if process is not None and process.poll() is not None:
                raise RuntimeError(f"exited with {process.returncode} before {url} answered 200")
            try:
                response = client.get(url)
                if response.status_code == 200:
                    return
                last = f"{response.status_code}: {response.text[:200]}"
            except httpx.HTTPError as exc:
                last = repr(exc)
            time.sleep(0.1)
    raise TimeoutError(f"{url} not 200 after {timeout_s:.0f} s ({last})")


def stop_process(process: subprocess.Popen[bytes], timeout_s: float = STOP_TIMEOUT_S) -> int:
    """SIGTERM, wait, then SIGKILL: the exit code (negative when killed)."""
    if process.poll() is None:
        process.send_signal(signal.SIGTERM)
        try:
            process.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait(timeout=10)
    return process.returncode


# --- the server ----------------------------------------------------------------------------


class Server(ServerProcess):
    """A running server (``server_harness``), mapping the ports the shipped files name onto its
    own free ones."""

    def port_for(self, shipped_port: int) -> int:
        """The test server's port standing in for a port the shipped files name."""
        return {HTTP_PORT: self.http_port, GRPC_PORT: self.grpc_port}[shipped_port]


def start_server(repository: Path, workdir: Path, *flags: str) -> Server:
    """``python -m geco_server.main`` on free loopback ports, waited on until /readyz is 200;
    stop it with ``server.stop()``."""
    factory = ServerFactory(
        repository,
        workdir,
        base_flags={"--threads": "1", "--log-format": "text"},
        ready_timeout_s=READY_TIMEOUT_S,
        process_type=Server,
    )
    server = factory(*flags)
    assert isinstance(server, Server)
    return server


def grpc_health(port: int, service: str = "", timeout_s: float = 5.0) -> str:
    """``grpc.health.v1.Health/Check`` on loopback: the status name (``SERVING``, …)."""
    import grpc
    from grpc_health.v1 import health_pb2, health_pb2_grpc

    with grpc.insecure_channel(f"127.0.0.1:{port}") as channel:
        stub = health_pb2_grpc.HealthStub(channel)
        reply = stub.Check(health_pb2.HealthCheckRequest(service=service), timeout=timeout_s)
    return health_pb2.HealthCheckResponse.ServingStatus.Name(reply.status)


def metric_families(exposition: str) -> dict[str, str]:
    """``# TYPE`` families of a /metrics page: family name → type."""
    families = {}
    for line in exposition.splitlines():
        if line.startswith("# TYPE "):
            _, _, name, kind = line.split(maxsplit=3)
            families[name] = kind
    return families


def series_names(families: Mapping[str, str]) -> set[str]:
    """Every series name Prometheus stores for these families (histogram parts, _created)."""
    names = set()
    for name, kind in families.items():
        if kind == "histogram":
            names |= {f"{name}_bucket", f"{name}_sum", f"{name}_count", f"{name}_created"}
        elif kind == "counter":
            base = name.removesuffix("_total")
            names |= {f"{base}_total", f"{base}_created"}
        else:
            names.add(name)
    return names


def sample_labels(exposition: str) -> dict[str, set[str]]:
    """Series name → the label names its samples carry on a /metrics page."""
    labels: dict[str, set[str]] = {}
    for line in exposition.splitlines():
        if not line or line.startswith("#"):
            continue
        match = re.match(r"([A-Za-z_:][A-Za-z0-9_:]*)(\{([^}]*)\})?", line)
        if match:
            names = set(re.findall(r'([A-Za-z_][A-Za-z0-9_]*)="', match.group(3) or ""))
            labels.setdefault(match.group(1), set()).update(names)
    return labels


# --- Prometheus -----------------------------------------------------------------------------

#: Grafana's template variables, as a dashboard's queries use them, with the values the test
#: queries Prometheus with (``$model`` = the dashboard's "All" value).
GRAFANA_VARIABLES = {
    "$__rate_interval": "1m",
    "$__interval": "15s",
    "$__range": "1h",
    "${model}": ".*",
    "$model": ".*",
}
#: Series Prometheus itself makes for every target.
PROMETHEUS_SERIES = {"up", "scrape_duration_seconds", "scrape_samples_scraped"}
TARGET_LABELS = {"job", "instance"}

_STRING = re.compile(r'"(?:[^"\\]|\\.)*"|\'(?:[^\'\\]|\\.)*\'|`[^`]*`')
_GROUPING = re.compile(r"\b(by|without|on|ignoring|group_left|group_right)\s*\(([^)]*)\)")
_WORD = re.compile(r"[A-Za-z_:][A-Za-z0-9_:]*")
_KEYWORDS = {"and", "or", "unless", "bool", "offset", "atan2", "inf", "nan"}
_SELECTOR = re.compile(r"([A-Za-z_:][A-Za-z0-9_:]*)\s*\{((?:[^}\"]|\"(?:[^\"\\]|\\.)*\")*)\}")
_MATCHER = re.compile(r'([A-Za-z_][A-Za-z0-9_]*)\s*(=~|!~|!=|=)\s*"((?:[^"\\]|\\.)*)"')


def substitute_grafana(expr: str) -> str:
    for name, value in sorted(GRAFANA_VARIABLES.items(), key=lambda kv: -len(kv[0])):
        expr = expr.replace(name, value)
    if "$" in expr:
        raise ValueError(f"unknown Grafana variable in {expr!r}: add it to GRAFANA_VARIABLES")
    return expr


def metric_names(expr: str) -> set[str]:
    """The metric (series) names a PromQL expression selects.

    Strings, label matchers, ranges and grouping clauses are removed; of the words left, those
    followed by ``(`` are functions or aggregations and the rest, less PromQL's keywords and
    the letters of numbers and durations, are metric names.
    """
    text = _STRING.sub('""', expr)
    text = re.sub(r"\{[^}]*\}", " ", text)
    text = re.sub(r"\[[^\]]*\]", " ", text)
    text = _GROUPING.sub(" ", text)
    names = set()
    for match in _WORD.finditer(text):
        word, before = match.group(), text[: match.start()]
        if before and (before[-1].isdigit() or before[-1] == "."):
            continue  # 1e3, 0.5, or a duration after offset
        if text[match.end() :].lstrip().startswith("("):
            continue  # a function or an aggregation
        if word.lower() in _KEYWORDS:
            continue
        names.add(word)
    return names


def grouping_labels(expr: str) -> set[str]:
    labels = set()
    for _, inside in _GROUPING.findall(_STRING.sub('""', expr)):
        labels |= {label.strip() for label in inside.split(",") if label.strip()}
    return labels


def label_matchers(expr: str) -> list[tuple[str, str, str, str]]:
    """``(metric, label, operator, value)`` of every ``metric{label op "value"}`` matcher."""
    found = []
    for metric, inside in _SELECTOR.findall(expr):
        for label, op, value in _MATCHER.findall(inside):
            found.append((metric, label, op, value))
    return found


def dashboard_queries(dashboard: Mapping[str, Any]) -> list[tuple[str, str]]:
    """``(where, PromQL)`` of every panel target (rows' nested panels too) and every
    ``label_values(metric, label)`` template query (as the selector ``metric``)."""
    queries = []

    def walk(panels: Iterable[Mapping[str, Any]]) -> None:
        for panel in panels:
            for target in panel.get("targets", []):
                if target.get("expr"):
                    queries.append(
                        (f"panel {panel.get('title')!r} {target['refId']}", target["expr"])
                    )
            walk(panel.get("panels", []))

    walk(dashboard.get("panels", []))
    for variable in dashboard.get("templating", {}).get("list", []):
        if variable.get("type") != "query":
            continue
        query = variable["query"]
        query = query.get("query", "") if isinstance(query, dict) else query
        match = re.fullmatch(r"\s*label_values\(\s*([^,]+?)\s*,\s*(\w+)\s*\)\s*", query)
        if not match:
            raise ValueError(f"template variable {variable['name']}: unsupported query {query!r}")
        queries.append((f"variable {variable['name']!r}", match.group(1)))
    return queries


def rule_expressions(rules_file: Path) -> list[tuple[str, str]]:
    """``(rule name, PromQL)`` of every recording and alerting rule in a rules file."""
    found = []
    for group in yaml.safe_load(rules_file.read_text())["groups"]:
        for rule in group["rules"]:
            found.append((rule.get("alert") or rule["record"], rule["expr"]))
    return found


def recorded_names(rules_files: Iterable[Path]) -> set[str]:
    return {
        rule["record"]
        for path in rules_files
        for group in yaml.safe_load(path.read_text())["groups"]
        for rule in group["rules"]
        if "record" in rule
    }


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


# --- Dockerfile and .dockerignore ------------------------------------------------------------


@dataclass
class Instruction:
    keyword: str
    value: str
    line: int


@dataclass
class Stage:
    base: str
    name: str | None
    instructions: list[Instruction] = field(default_factory=list)


@dataclass
class Dockerfile:
    global_args: dict[str, str]
    stages: list[Stage]

    def stage(self, name: str) -> Stage:
        for stage in self.stages:
            if stage.name == name:
                return stage
        raise KeyError(name)

    def final(self) -> Stage:
        return self.stages[-1]


def parse_dockerfile(text: str) -> Dockerfile:
    """Instructions with their continuation lines joined (comment lines inside skipped)."""
    joined: list[tuple[int, str]] = []
    current, start = "", 0
    for number, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if not current and (not line or line.startswith("#")):
            continue
        if current and line.startswith("#"):
            continue
        if not current:
            start = number
        if line.endswith("\\"):
            current += line[:-1] + " "
            continue
        joined.append((start, current + line))
        current = ""
    global_args: dict[str, str] = {}
    stages: list[Stage] = []
    for number, line in joined:
        keyword, _, value = line.partition(" ")
        keyword, value = keyword.upper(), value.strip()
        if keyword == "FROM":
            parts = value.split()
            name = parts[2] if len(parts) == 3 and parts[1].upper() == "AS" else None
            stages.append(Stage(parts[0], name))
        elif not stages:
            if keyword != "ARG":
                raise ValueError(f"line {number}: {keyword} before the first FROM")
            key, _, default = value.partition("=")
            global_args[key] = default
        else:
            stages[-1].instructions.append(Instruction(keyword, value, number))
    return Dockerfile(global_args, stages)


def expand(value: str, variables: Mapping[str, str]) -> str:
    """Docker's ``$VAR`` / ``${VAR}`` substitution (unknown variables are left alone)."""

    def replace(match: re.Match[str]) -> str:
        name = match.group(1) or match.group(2)
        return variables.get(name, match.group(0))

    return re.sub(r"\$\{([A-Za-z_][A-Za-z0-9_]*)\}|\$([A-Za-z_][A-Za-z0-9_]*)", replace, value)


def env_pairs(value: str) -> list[tuple[str, str]]:
    pairs = []
    for token in shlex.split(value):
        if "=" not in token:
            raise ValueError(f"ENV {value!r}: use the KEY=value form")
        key, _, val = token.partition("=")
        pairs.append((key, val))
    return pairs


def exec_form(value: str) -> list[str]:
    """The JSON array of an exec-form instruction (a shell form raises)."""
    parsed = json.loads(value)
    if not isinstance(parsed, list) or not all(isinstance(p, str) for p in parsed):
        raise ValueError(f"not exec form: {value!r}")
    return parsed


class DockerIgnore:
    """``.dockerignore`` as Docker reads it: patterns relative to the context, ``*`` and ``?``
    within one path element, ``**`` across any number, ``!`` re-includes, the last matching
    pattern wins, and a pattern that matches a folder matches everything under it."""

    def __init__(self, text: str) -> None:
        self.rules: list[tuple[bool, re.Pattern[str]]] = []
        self._includes: list[str] = []
        for raw in text.splitlines():
            line = raw.strip()
            if not line or line.startswith("#"):
                continue
            negated = line.startswith("!")
            pattern = line[1:].strip() if negated else line
            pattern = os.path.normpath(pattern.strip("/")).replace(os.sep, "/")
            self.rules.append((negated, re.compile(self._regex(pattern))))
            if negated:
                self._includes.append(pattern)

    @staticmethod
    def _regex(pattern: str) -> str:
        out, i = [], 0
        while i < len(pattern):
            if pattern.startswith("**/", i):
                out.append("(?:.*/)?")
                i += 3
            elif pattern.startswith("**", i):
                out.append(".*")
                i += 2
            elif pattern[i] == "*":
                out.append("[^/]*")
                i += 1
            elif pattern[i] == "?":
                out.append("[^/]")
                i += 1
            else:
                out.append(re.escape(pattern[i]))
                i += 1
        return "".join(out)

    def excluded(self, relative: str) -> bool:
        parts = relative.strip("/").split("/")
        prefixes = ["/".join(parts[: n + 1]) for n in range(len(parts))]
        excluded = False
        for negated, regex in self.rules:
            if any(regex.fullmatch(prefix) for prefix in prefixes):
                excluded = not negated
        return excluded

    def _prunable(self, folder: str) -> bool:
        """An excluded folder under which no ``!`` pattern could re-include anything."""
        if not self.excluded(folder):
            return False
        return not any(p.startswith((folder + "/", "*", "?")) for p in self._includes)

    def context_files(self, root: Path) -> Iterator[str]:
        """Relative paths of the files Docker would send as the build context."""
        for folder, dirs, files in os.walk(root):
            rel = Path(folder).relative_to(root).as_posix()
            rel = "" if rel == "." else rel + "/"
            dirs[:] = [d for d in dirs if not self._prunable(rel + d)]
            for name in files:
                if not self.excluded(rel + name):
                    yield rel + name


# --- kustomize ------------------------------------------------------------------------------

#: List fields that a strategic merge patch merges by ``name`` (as Kubernetes' patchMergeKey
#: says for these); every other list is replaced, as for tolerations and HPA metrics.
MERGE_BY_NAME = {"containers", "initContainers", "env", "volumes", "volumeMounts"}
KUSTOMIZATION_FIELDS = {"apiVersion", "kind", "resources", "patches", "images"}


def strategic_merge(target: Any, patch: Any, key: str = "") -> Any:
    if isinstance(target, dict) and isinstance(patch, dict):
        merged = dict(target)
        for k, v in patch.items():
            merged[k] = strategic_merge(target[k], v, k) if k in target else copy.deepcopy(v)
        return merged
    if isinstance(target, list) and isinstance(patch, list) and key in MERGE_BY_NAME:
        merged_list = [copy.deepcopy(item) for item in target]
        for item in patch:
            names = [t.get("name") for t in merged_list]
            if item.get("name") in names:
                at = names.index(item["name"])
                merged_list[at] = strategic_merge(merged_list[at], item)
            else:
                merged_list.append(copy.deepcopy(item))
        return merged_list
    return copy.deepcopy(patch)


def pod_containers(doc: Mapping[str, Any]) -> list[dict[str, Any]]:
    spec = doc.get("spec", {})
    if doc.get("kind") in ("Deployment", "StatefulSet", "DaemonSet", "Job"):
        return spec["template"]["spec"].get("containers", [])
    if doc.get("kind") == "InferenceService":
        return spec["predictor"].get("containers", [])
    return []


def render_kustomization(folder: Path) -> list[dict[str, Any]]:
    """A small kustomize for the features deploy/k8s uses: ``resources`` (files and
    kustomization folders), ``patches`` (strategic merge patch files, matched by kind and
    name) and ``images`` (newName / newTag). Anything else in a kustomization fails loudly."""
    kustomization = yaml.safe_load((folder / "kustomization.yaml").read_text())
    unknown = set(kustomization) - KUSTOMIZATION_FIELDS
    if unknown:
        raise ValueError(f"{folder}: the test renderer does not implement {sorted(unknown)}")
    docs: list[dict[str, Any]] = []
    for resource in kustomization.get("resources", []):
        path = (folder / resource).resolve()
        docs += render_kustomization(path) if path.is_dir() else load_yaml_documents(path)
    for patch in kustomization.get("patches", []):
        if set(patch) != {"path"}:
            raise ValueError(f"{folder}: only `patches: - path:` is implemented, got {patch}")
        for change in load_yaml_documents(folder / patch["path"]):
            matches = [
                i
                for i, doc in enumerate(docs)
                if doc["kind"] == change["kind"]
                and doc["metadata"]["name"] == change["metadata"]["name"]
            ]
            if len(matches) != 1:
                raise ValueError(f"{folder}/{patch['path']}: {len(matches)} targets")
            docs[matches[0]] = strategic_merge(docs[matches[0]], change)
    for image in kustomization.get("images", []):
        for doc in docs:
            for container in pod_containers(doc):
                name, _, tag = container["image"].rpartition(":")
                if not name or "/" in tag:
                    name, tag = container["image"], ""
                if name == image["name"]:
                    new_name = image.get("newName", name)
                    new_tag = image.get("newTag", tag)
                    container["image"] = f"{new_name}:{new_tag}" if new_tag else new_name
    return docs


def kubectl_kustomize(folder: Path, kubectl: str) -> list[dict[str, Any]]:
    rendered = subprocess.run(
        [kubectl, "kustomize", str(folder)], capture_output=True, text=True, timeout=60, check=False
    )
    if rendered.returncode != 0:
        raise RuntimeError(f"kubectl kustomize {folder}: {rendered.stderr}")
    return [doc for doc in yaml.safe_load_all(rendered.stdout) if doc]


def by_kind_and_name(docs: Sequence[Mapping[str, Any]]) -> dict[tuple[str, str], Any]:
    keyed = {(d["kind"], d["metadata"]["name"]): d for d in docs}
    if len(keyed) != len(docs):
        raise ValueError("two resources share a kind and name")
    return keyed


# --- running a Dockerfile outside Docker ------------------------------------------------------

#: The PATH of the python:3.11-slim images, with this machine's CPython standing in for theirs.
BASE_IMAGE_PATH = os.pathsep.join(
    [
        str(Path(getattr(sys, "_base_executable", sys.executable)).parent),
        "/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin",
    ]
)
#: RUN commands the emulation executes, and those it may skip (they need root, and the test
#: runs the server as the calling user anyway). Any other command fails the test, so a new
#: build step cannot go unexercised.
RUNNABLE = {"python", "pip"}
SKIPPABLE = {"groupadd", "useradd"}
#: PyTorch's CPU wheel index: this machine has no route to it, but its pip is configured to
#: find the same torch==2.13.0 CPU build on local disk, so `--index-url` of it is dropped.
LOCAL_INDEXES = {"https://download.pytorch.org/whl/cpu"}


@dataclass
class ImageConfig:
    """What a built image runs with: its environment and start command, in container paths."""

    env: dict[str, str]
    workdir: str
    user: str | None = None
    expose: list[str] = field(default_factory=list)
    entrypoint: list[str] = field(default_factory=list)
    cmd: list[str] = field(default_factory=list)
    healthcheck: list[str] = field(default_factory=list)
    stopsignal: str | None = None


@dataclass
class BuildLog:
    ran: list[list[str]] = field(default_factory=list)
    skipped: list[list[str]] = field(default_factory=list)
    copied: list[tuple[str, str]] = field(default_factory=list)


class DockerBuildEmulator:
    """Builds one target of a Dockerfile into a folder that stands in for the image's root
    filesystem: RUN steps run with the image's ENV (container paths mapped into the folder),
    COPY copies from the context as ``.dockerignore`` filters it, and stages share the folder
    (so ``COPY --from=builder /opt/venv /opt/venv`` is the venv already there)."""

    def __init__(
        self,
        dockerfile: Dockerfile,
        context: Path,
        root: Path,
        build_args: Mapping[str, str] | None = None,
        timeout_s: float = 600.0,
    ) -> None:
        self.dockerfile = dockerfile
        self.context = context
        self.root = root
        self.ignore = DockerIgnore((context / ".dockerignore").read_text())
        self.args = {**dockerfile.global_args, **(build_args or {})}
        self.timeout_s = timeout_s
        self.log = BuildLog()
        self._built: dict[str, ImageConfig] = {}

    def host_path(self, container_path: str) -> Path:
        return self.root / container_path.lstrip("/")

    def map_value(self, value: str) -> str:
        """A container path (or PATH-like list) as a path on this machine."""
        parts = value.split(os.pathsep)
        mapped = [
            str(self.host_path(p)) if p.startswith("/") and self.host_path(p).exists() else p
            for p in parts
        ]
        return os.pathsep.join(mapped)

    def build(self, stage: Stage | None = None) -> ImageConfig:
        stage = stage or self.dockerfile.final()
        key = stage.name or "<final>"
        if key in self._built:
            return self._built[key]
        base = expand(stage.base, self.args)
        names = {s.name for s in self.dockerfile.stages}
        if base in names:
            parent = self.build(self.dockerfile.stage(base))
            config = copy.deepcopy(parent)
        else:
            config = ImageConfig(env={"PATH": BASE_IMAGE_PATH}, workdir="/")
        stage_args: dict[str, str] = {}
        for ins in stage.instructions:
            variables = {**stage_args, **config.env}
            if ins.keyword == "ARG":
                name, _, default = ins.value.partition("=")
                stage_args[name] = self.args.get(name, default)
            elif ins.keyword == "ENV":
                for k, v in env_pairs(ins.value):
                    config.env[k] = expand(v, {**variables, "PATH": config.env["PATH"]})
            elif ins.keyword == "WORKDIR":
                workdir = expand(ins.value, variables)
                config.workdir = (
                    workdir if workdir.startswith("/") else f"{config.workdir}/{workdir}"
                )
                self.host_path(config.workdir).mkdir(parents=True, exist_ok=True)
            elif ins.keyword == "COPY":
                self._copy(expand(ins.value, variables), config)
            elif ins.keyword == "RUN":
                self._run(expand(ins.value, variables), config)
            elif ins.keyword == "USER":
                config.user = ins.value
            elif ins.keyword == "EXPOSE":
                config.expose = ins.value.split()
            elif ins.keyword == "ENTRYPOINT":
                config.entrypoint = exec_form(ins.value)
                config.cmd = []  # as Docker does: a new ENTRYPOINT resets the inherited CMD
            elif ins.keyword == "CMD":
                config.cmd = exec_form(ins.value)
            elif ins.keyword == "HEALTHCHECK":
                _, _, command = ins.value.partition(" CMD ")
                config.healthcheck = exec_form(command.strip())
            elif ins.keyword == "STOPSIGNAL":
                config.stopsignal = ins.value
            elif ins.keyword not in ("LABEL",):
                raise ValueError(f"line {ins.line}: the emulation does not know {ins.keyword}")
        self._built[key] = config
        return config

    def _copy(self, value: str, config: ImageConfig) -> None:
        tokens = shlex.split(value)
        flags = {t.split("=", 1)[0]: t.partition("=")[2] for t in tokens if t.startswith("--")}
        paths = [t for t in tokens if not t.startswith("--")]
        *sources, dest = paths
        if not dest.startswith("/"):
            dest = f"{config.workdir.rstrip('/')}/{dest}"
        into_folder = dest.endswith("/") or len(sources) > 1
        if "--from" in flags:
            self.build(self.dockerfile.stage(flags["--from"]))
            for source in sources:
                if source.rstrip("/") != dest.rstrip("/"):
                    shutil.copytree(
                        self.host_path(source), self.host_path(dest), dirs_exist_ok=True
                    )
                self.log.copied.append((f"{flags['--from']}:{source}", dest))
            return
        for source in sources:
            self._copy_from_context(source.rstrip("/"), dest, into_folder)
            self.log.copied.append((source, dest))

    def _copy_from_context(self, source: str, dest: str, into_folder: bool) -> None:
        path = self.context / source
        if not path.exists() or self.ignore.excluded(source):
            raise FileNotFoundError(f"COPY {source}: not in the build context")
        if path.is_dir():
            target = self.host_path(dest)
            for file in self.ignore.context_files(self.context):
                if file.startswith(source + "/"):
                    out = target / file[len(source) + 1 :]
                    out.parent.mkdir(parents=True, exist_ok=True)
                    shutil.copy2(self.context / file, out)
        else:
            target = self.host_path(dest) / path.name if into_folder else self.host_path(dest)
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(path, target)

    def _run(self, command: str, config: ImageConfig) -> None:
        tokens = shlex.split(command)
        if any(t in (";", "|", "||") for t in tokens):
            raise ValueError(f"RUN {command!r}: only `a && b` chains are emulated")
        steps: list[list[str]] = [[]]
        for token in tokens:
            if token == "&&":
                steps.append([])
            else:
                steps[-1].append(token)
        env = self.run_env(config)
        for step in steps:
            if step[0] in SKIPPABLE:
                self.log.skipped.append(step)
                continue
            if step[0] not in RUNNABLE:
                raise ValueError(f"RUN step {step}: not emulated (add it to RUNNABLE or SKIPPABLE)")
            argv = self._pip_mapped(step) if step[0] == "pip" else list(step)
            argv = [str(self.host_path(a)) if a.startswith("/") else a for a in argv]
            program = shutil.which(argv[0], path=env["PATH"])
            if program is None and argv[0] == "python":  # the base image's own Python
                program = getattr(sys, "_base_executable", sys.executable)
            if program is None:
                raise FileNotFoundError(f"RUN {step}: {argv[0]} is not on the image's PATH")
            if argv[0] == "pip" and not Path(program).is_relative_to(self.root):
                raise AssertionError(f"RUN {step}: pip resolves to {program}, outside the image")
            self.host_path(config.workdir).mkdir(parents=True, exist_ok=True)
            done = subprocess.run(
                [program, *argv[1:]],
                cwd=self.host_path(config.workdir),
                env=env,
                capture_output=True,
                text=True,
                timeout=self.timeout_s,
                check=False,
            )
            if done.returncode != 0:
                raise RuntimeError(
                    f"RUN {' '.join(step)} exited {done.returncode}:\n"
                    f"{done.stdout[-3000:]}\n{done.stderr[-3000:]}"
                )
            self.log.ran.append(step)

    @staticmethod
    def _pip_mapped(step: list[str]) -> list[str]:
        argv, i = [], 0
        while i < len(step):
            token = step[i]
            if (
                token in ("--index-url", "-i")
                and i + 1 < len(step)
                and step[i + 1] in LOCAL_INDEXES
            ):
                i += 2
                continue
            if token.startswith("--index-url=") and token.split("=", 1)[1] in LOCAL_INDEXES:
                i += 1
                continue
            argv.append(token)
            i += 1
        return argv

    def run_env(
        self, config: ImageConfig, overrides: Mapping[str, str] | None = None
    ) -> dict[str, str]:
        """The image's environment with container paths mapped (plus HOME and the caller's
        pip settings, which only the emulation's installs read)."""
        env = {k: self.map_value(v) for k, v in config.env.items()}
        env.setdefault("HOME", str(self.root / "home"))
        for k, v in os.environ.items():
            if k.startswith(("PIP_", "OPENBLAS_")) or k in ("LANG", "LC_ALL", "SSL_CERT_FILE"):
                env.setdefault(k, v)
        env.update(overrides or {})
        return env

    def command(self, argv: Sequence[str], env: Mapping[str, str]) -> list[str]:
        """An exec-form command as this machine runs it: the program found on the image's PATH,
        container paths mapped."""
        program = shutil.which(argv[0], path=env["PATH"])
        if program is None:
            raise FileNotFoundError(f"{argv[0]} is not on the image's PATH")
        rest = [self.map_value(a) if a.startswith("/") else a for a in argv[1:]]
        return [program, *rest]
