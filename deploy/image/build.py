#!/usr/bin/env python3
"""``make image``: build the geco-serve image with whichever engine works here.

    python3 deploy/image/build.py                   # geco-serve:latest and geco-serve:<version>
    python3 deploy/image/build.py --variant cuda    # geco-serve:latest-cuda, :<version>-cuda

- **Engine**: Docker when ``docker info`` answers (a daemon, not just the CLI), else podman
  (``engine.py``: runc, ulimits). ``--engine`` or ``GECO_CONTAINER_ENGINE`` picks one.
- **Base image** (``PYTHON_IMAGE``, python:3.11-slim-bookworm): used when the engine has it or
  can pull it. Where no registry answers, a Debian bookworm base with the same Python 3.11 is
  made with ``debootstrap --variant=minbase`` from the host's own Debian mirror and imported as
  ``localhost/geco-serve-base:bookworm`` (once: the engine's image store is the cache).
- **Packages**: the build's ``pip`` sees what the host's ``pip`` sees. The host's pip settings
  (``pip config list``: index, extra indexes, find-links, CA bundle, constraints, timeouts) go
  into the build as ``/etc/pip.conf``, with every local folder or file they name mounted
  read-only at the same path (podman ``--volume``: only RUN steps see them, the image keeps
  nothing of them), and the build runs on the host's network. The CPU torch wheel then comes
  from the host's index (``TORCH_INDEX_URL``/``TORCH_EXTRA_INDEX_URL``), not PyTorch's, which
  stays the Dockerfile's default for everyone else. ``--no-host-pip`` builds as the Dockerfile
  says. Docker's ``build`` cannot mount folders, so with Docker only the host's http(s) indexes
  are passed on.
- Prints the tags, the build time and the image size.
"""

from __future__ import annotations

import argparse
import fcntl
import os
import re
import shlex
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from urllib.parse import unquote, urlsplit

sys.path.insert(0, str(Path(__file__).resolve().parent))
from engine import Engine, EngineError, HelperSpin, find_engine, run_bounded

ROOT = Path(__file__).resolve().parents[2]
DOCKERFILE = ROOT / "Dockerfile"
NAME = "geco-serve"
DEFAULT_BASE = "python:3.11-slim-bookworm"
BASE_TAG = "localhost/geco-serve-base:bookworm"
#: What the debootstrapped base holds: Python 3.11 as ``python`` (as the python images have
#: it), its venv module, and the CA certificates; minbase brings passwd (groupadd, useradd).
BASE_PACKAGES = ("python3", "python3-venv", "python-is-python3", "ca-certificates")
DEBIAN_MIRROR = "http://deb.debian.org/debian"
#: Time limits: debootstrap fetches ~100 packages from the mirror (2 to 11 minutes seen here);
#: an import takes seconds, so one past its limit has hung and is tried again.
DEBOOTSTRAP_TIMEOUT_S = 1200.0
IMPORT_TIMEOUT_S = 180.0
IMPORT_ATTEMPTS = 3
HELPER_SPIN_ATTEMPTS = 3
BUILD_STEP_TIMEOUT_S = 1500.0
#: One build at a time per machine: a second ``make image`` waits here, then finds the layers
#: (and the base) cached, as the container tests' build does after CI's early one.
LOCK_PATH = Path(tempfile.gettempdir()) / "geco-serve-image-build.lock"
#: pip settings worth carrying into the build (not: target, prefix, user, cache-dir, …).
PIP_KEYS = (
    "index-url",
    "extra-index-url",
    "find-links",
    "no-index",
    "trusted-host",
    "cert",
    "client-cert",
    "constraint",
    "proxy",
    "timeout",
    "default-timeout",
    "retries",
    "prefer-binary",
    "only-binary",
)
PATH_KEYS = ("cert", "client-cert", "constraint")
URL_LIST_KEYS = ("index-url", "extra-index-url", "find-links")
PYPI = "https://pypi.org/simple"


def project_version() -> str:
    text = (ROOT / "pyproject.toml").read_text()
    match = re.search(r'(?m)^version\s*=\s*"([^"]+)"', text)
    if not match:
        raise SystemExit("no version in pyproject.toml")
    return match.group(1)


# --- the host's pip configuration ---------------------------------------------------------


@dataclass
class PipSetup:
    """The host's pip settings as the build sees them."""

    settings: dict[str, str] = field(default_factory=dict)
    #: Local files and folders the settings name (mounted at the same path).
    paths: list[Path] = field(default_factory=list)

    @property
    def index_url(self) -> str:
        return self.settings.get("index-url", PYPI)

    @property
    def extra_index_urls(self) -> str:
        return self.settings.get("extra-index-url", "")

    def conf(self) -> str:
        lines = [
            "# The host's pip settings, for the build's RUN steps only (make image)",
            "[global]",
        ]
        lines += [f"{key} = {value}" for key, value in self.settings.items()]
        return "\n".join(lines) + "\n"

    def http_only(self) -> PipSetup:
        """Only what works without mounts: http(s) indexes (Docker's build)."""
        keep = {}
        for key, value in self.settings.items():
            if key in URL_LIST_KEYS:
                urls = [u for u in value.split() if urlsplit(u).scheme in ("http", "https")]
                if urls:
                    keep[key] = " ".join(urls)
            elif key not in PATH_KEYS:
                keep[key] = value
        return PipSetup(keep, [])


def _pip_config_lines() -> list[str]:
    for argv in ([sys.executable, "-m", "pip"], ["pip3"], ["pip"]):
        if argv[0] != sys.executable and shutil.which(argv[0]) is None:
            continue
        try:
            done = subprocess.run(
                [*argv, "config", "list"], capture_output=True, text=True, timeout=60, check=False
            )
        except OSError:
            continue
        if done.returncode == 0:
            return done.stdout.splitlines()
    return []


def host_pip_setup() -> PipSetup:
    """``pip config list`` of the host (files, then PIP_* variables, which win)."""
    files: dict[str, str] = {}
    env: dict[str, str] = {}
    for line in _pip_config_lines():
        scope_key, sep, raw = line.partition("=")
        if not sep:
            continue
        scope, _, key = scope_key.rpartition(".")
        try:
            (value,) = shlex.split(raw)
        except ValueError:
            continue
        if key in PIP_KEYS and scope in ("global", "install", ":env:"):
            (env if scope == ":env:" else files)[key] = value
    settings = {**files, **env}
    paths: list[Path] = []
    for key, value in settings.items():
        candidates = value.split() if key in URL_LIST_KEYS else [value] if key in PATH_KEYS else []
        for item in candidates:
            parts = urlsplit(item)
            if parts.scheme in ("http", "https"):
                continue
            path = Path(unquote(parts.path) if parts.scheme == "file" else item)
            if key in ("index-url", "extra-index-url") and path.name == "simple":
                path = path.parent  # a local index links to files beside simple/ (../files)
            if path.is_absolute() and path.exists() and path not in paths:
                paths.append(path)
    return PipSetup(settings, paths)


# --- the base image -----------------------------------------------------------------------


def debian_mirror() -> str:
    """The first Debian archive this host's apt uses (deb822 or one-line sources)."""
    sources = [Path("/etc/apt/sources.list"), *sorted(Path("/etc/apt/sources.list.d").glob("*"))]
    for source in sources:
        try:
            text = source.read_text()
        except OSError:
            continue
        for match in re.finditer(r"(?m)^(?:URIs:\s*|deb\s+(?:\[[^\]]*\]\s+)?)(\S+)", text):
            uri = match.group(1).rstrip("/")
            if uri.endswith("/debian") and "security" not in uri:
                return uri
    return DEBIAN_MIRROR


def debootstrap_base(engine: Engine, tag: str = BASE_TAG) -> str:
    """A bookworm base with Python 3.11, made without any registry (about a minute)."""
    if shutil.which("debootstrap") is None:
        raise SystemExit(
            "no registry provides the base image and debootstrap is missing: "
            "apt-get install debootstrap, or pass --base IMAGE"
        )
    if os.geteuid() != 0:
        raise SystemExit("debootstrap needs root; or pass --base IMAGE")
    mirror = debian_mirror()
    print(f"base image: debootstrap bookworm from {mirror} → {tag}", flush=True)
    started = time.monotonic()
    with tempfile.TemporaryDirectory(prefix="geco-base-", dir="/var/tmp") as tmp:
        rootfs = Path(tmp) / "rootfs"
        done = run_bounded(
            [
                "debootstrap",
                "--variant=minbase",
                f"--include={','.join(BASE_PACKAGES)}",
                "bookworm",
                str(rootfs),
                mirror,
            ],
            timeout=DEBOOTSTRAP_TIMEOUT_S,
        )
        if done.returncode != 0:
            raise SystemExit(f"debootstrap failed:\n{done.stdout[-3000:]}\n{done.stderr[-3000:]}")
        # No package caches, and none of the host's resolver or hostname in the image.
        for leftover in ("var/cache/apt/archives", "var/lib/apt/lists"):
            for item in (rootfs / leftover).glob("*"):
                if item.is_file():
                    item.unlink()
        for name in ("etc/resolv.conf", "etc/hostname"):
            (rootfs / name).unlink(missing_ok=True)
        archive = Path(tmp) / "rootfs.tar"
        packed = run_bounded(
            ["tar", "-C", str(rootfs), "--numeric-owner", "-cf", str(archive), "."], timeout=600
        )
        if packed.returncode != 0:
            raise SystemExit(f"tar of the base failed:\n{packed.stderr[-3000:]}")
        import_base(engine, archive, tag)
    print(f"base image: {tag} in {time.monotonic() - started:.0f} s", flush=True)
    return tag


def build_step(command: list[str]) -> subprocess.CompletedProcess[str]:
    """One ``build`` invocation, its output to ours; run again (from the layer cache) where a
    helper of the engine spun and was killed (``engine.HelperSpin``)."""
    for attempt in range(1, HELPER_SPIN_ATTEMPTS + 1):
        try:
            return run_bounded(command, timeout=BUILD_STEP_TIMEOUT_S, output=sys.stdout)
        except HelperSpin as spin:
            print(
                f"make image: {str(spin.stderr).strip().splitlines()[-1]} "
                f"(attempt {attempt} of {HELPER_SPIN_ATTEMPTS}); killed, building again",
                flush=True,
            )
    raise EngineError(f"the engine's helpers spun {HELPER_SPIN_ATTEMPTS} times: giving up")


def import_base(engine: Engine, archive: Path, tag: str) -> None:
    """``import`` the base's archive (seconds), tried again where it hangs: podman 4.3's import
    now and then spins without end (the engine kills it with its helpers at the time limit)."""
    for attempt in range(1, IMPORT_ATTEMPTS + 1):
        try:
            engine.run(
                "import",
                "--change",
                "ENV=LANG=C.UTF-8",
                "--change",
                "ENV=PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin",
                "--change",
                'CMD=["python3"]',
                str(archive),
                tag,
                timeout=IMPORT_TIMEOUT_S,
            )
            return
        except subprocess.TimeoutExpired:
            print(
                f"base image: import hung past {IMPORT_TIMEOUT_S:.0f} s "
                f"(attempt {attempt} of {IMPORT_ATTEMPTS}); killed",
                flush=True,
            )
    raise EngineError(f"{engine.name} import of the base hung {IMPORT_ATTEMPTS} times")


def qualified(image: str) -> str:
    """A short Docker Hub name as podman needs it spelled out (no short-name prompt)."""
    first = image.split("/", 1)[0]
    if "/" not in image:
        return f"docker.io/library/{image}"
    if "." not in first and ":" not in first and first != "localhost":
        return f"docker.io/{image}"
    return image


def resolve_base(engine: Engine, requested: str) -> str:
    """``auto``: the Dockerfile's default base if the engine has it or can pull it, else the
    cached debootstrapped one, else a new debootstrapped one."""
    if requested != "auto":
        return requested
    name = qualified(DEFAULT_BASE) if engine.is_podman else DEFAULT_BASE
    if engine.image_exists(name):
        return name
    pulled = engine.run("pull", name, check=False, timeout=900)
    if pulled.returncode == 0:
        return name
    print(f"base image: {name} cannot be pulled ({pulled.stderr.strip()[-200:]})", flush=True)
    if engine.image_exists(BASE_TAG):
        print(f"base image: {BASE_TAG} (cached)", flush=True)
        return BASE_TAG
    return debootstrap_base(engine)


# --- the build ----------------------------------------------------------------------------


def build_command(
    engine: Engine,
    dockerfile: Path,
    tags: list[str],
    variant: str,
    base: str,
    pip: PipSetup | None,
    conf_path: Path | None,
    extra_args: list[str],
    target: str | None = None,
) -> list[str]:
    """The build's argv; with ``conf_path`` (podman) the host's pip settings and the local
    folders they name are mounted into every RUN step."""
    argv = engine.cmd("build", "-f", str(dockerfile), "--network", "host")
    if engine.is_podman:  # the OCI format has no HEALTHCHECK: podman would drop it
        argv += ["--format", "docker"]
    for tag in tags:
        argv += ["-t", tag]
    if target:
        argv += ["--target", target]
    args = {"VARIANT": variant, "PYTHON_IMAGE": base}
    if pip is not None:
        args["TORCH_INDEX_URL"] = pip.index_url
        args["TORCH_EXTRA_INDEX_URL"] = pip.extra_index_urls
    for key, value in args.items():
        argv += ["--build-arg", f"{key}={value}"]
    for item in extra_args:
        argv += ["--build-arg", item]
    if engine.is_podman:
        argv += engine.run_flags
        if pip is not None and conf_path is not None:  # only while they are needed
            argv += ["--volume", f"{conf_path}:/etc/pip.conf:ro"]
            for path in pip.paths:
                argv += ["--volume", f"{path}:{path}:ro"]
    argv.append(str(ROOT))
    return argv


def podman_skips_variable_stages(engine: Engine) -> bool:
    """buildah before 1.29 (podman before 4.4) skips a stage that ``FROM`` names through a
    build argument as unused, then looks for an image of that name."""
    if not engine.is_podman:
        return False
    out = engine.run("version", "--format", "{{.Client.Version}}", check=False, timeout=60)
    match = re.match(r"(\d+)\.(\d+)", out.stdout.strip())
    return bool(match) and (int(match.group(1)), int(match.group(2))) < (4, 4)


def dockerfile_for(engine: Engine, variant: str, folder: Path) -> Path:
    """The Dockerfile, or for older buildah a copy with ``FROM torch-${VARIANT}`` spelled out
    (``--skip-unused-stages=false`` would work too, but builds the other variant's torch)."""
    if not podman_skips_variable_stages(engine):
        return DOCKERFILE
    text = DOCKERFILE.read_text()
    reference = "FROM torch-${VARIANT} AS builder"
    if reference not in text:
        raise SystemExit(f"the Dockerfile no longer says {reference!r}: update {__file__}")
    resolved = folder / "Dockerfile"
    resolved.write_text(text.replace(reference, f"FROM torch-{variant} AS builder"))
    return resolved


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--engine", choices=("docker", "podman"), default=None)
    parser.add_argument("--name", default=NAME, help="image name (default %(default)s)")
    parser.add_argument("--variant", choices=("cpu", "cuda"), default="cpu")
    parser.add_argument("--base", default="auto", help="PYTHON_IMAGE; auto: see the docstring")
    parser.add_argument(
        "--no-host-pip", action="store_true", help="build with the Dockerfile's own indexes"
    )
    parser.add_argument("--build-arg", action="append", default=[], metavar="KEY=VALUE")
    args = parser.parse_args(argv)

    engine = find_engine(args.engine)
    if engine is None:
        print(
            "make image: no container engine answers here (`docker info` and `podman info` "
            "fail); install podman (Debian: apt-get install podman runc)",
            file=sys.stderr,
        )
        return 1
    with open(LOCK_PATH, "a") as lock:
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            print(f"make image: waiting for the build that holds {LOCK_PATH}", flush=True)
            fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            return build(engine, args)
        except subprocess.TimeoutExpired as exc:
            print(
                f"make image: {shlex.join(exc.cmd[:4])} … ran past {exc.timeout:.0f} s; killed",
                file=sys.stderr,
            )
            return 1


def build(engine: Engine, args: argparse.Namespace) -> int:
    """Resolve the base, build the image's stages, print its size (the lock held)."""
    version = project_version()
    suffix = "" if args.variant == "cpu" else f"-{args.variant}"
    tags = [f"{args.name}:latest{suffix}", f"{args.name}:{version}{suffix}"]
    started = time.monotonic()
    try:
        base = resolve_base(engine, args.base)
        pip = None if args.no_host_pip else host_pip_setup()
        if pip is not None and not engine.is_podman:
            pip = pip.http_only()
        with tempfile.TemporaryDirectory(prefix="geco-image-") as tmp:
            conf_path = None
            if pip is not None:
                conf_path = Path(tmp) / "pip.conf"
                conf_path.write_text(pip.conf())
                conf_path.chmod(0o644)
            dockerfile = dockerfile_for(engine, args.variant, Path(tmp))
            steps = []
            if engine.is_podman and conf_path is not None:
                # buildah leaves the mount points of --volume in every layer a RUN step makes
                # (an empty /etc/pip.conf, /opt/wheels, …). So the stages that install go
                # first, with the mounts; then the image is built without them, its install
                # stages coming from the layer cache and its runtime stage made clean.
                steps.append(
                    build_command(
                        engine, dockerfile, [], args.variant, base, pip, conf_path,
                        args.build_arg, target="builder",
                    )
                )  # fmt: skip
                conf_path = None
            steps.append(
                build_command(
                    engine, dockerfile, tags, args.variant, base, pip, conf_path, args.build_arg
                )
            )
            build_started = time.monotonic()
            for command in steps:
                print("+ " + shlex.join(command), flush=True)
                done = build_step(command)
                if done.returncode != 0:
                    print(f"make image: the build failed ({done.returncode})", file=sys.stderr)
                    return done.returncode
            build_s = time.monotonic() - build_started
        size = engine.image_size(tags[0])
    except EngineError as exc:
        print(f"make image: {exc}", file=sys.stderr)
        return 1
    total_s = time.monotonic() - started
    print(
        f"built {' '.join(tags)} with {engine.name} on {base}: {size / 1e9:.2f} GB "
        f"({size / 2**20:.0f} MiB), build {build_s:.0f} s, {total_s:.0f} s in all"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
