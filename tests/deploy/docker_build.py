"""Running a Dockerfile outside Docker: its RUN, COPY and ENV steps into a folder that stands
in for the image's root filesystem, and its start command as this machine runs it."""

from __future__ import annotations

import copy
import os
import shlex
import shutil
import subprocess
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from .dockerfile import Dockerfile, DockerIgnore, Stage, env_pairs, exec_form, expand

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
#: find the same torch==2.13.0 CPU build on local disk, so `--index-url` of it is dropped
#: (the emulation's default build arguments point TORCH_INDEX_URL there, as the Dockerfile).
LOCAL_INDEXES = {"https://download.pytorch.org/whl/cpu"}
#: Variables a RUN step may set for its one command (``KEY=value cmd``): pip's own settings.
STEP_VARIABLES = ("PIP_",)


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
        for original in steps:
            step, env = list(original), self.run_env(config)
            while step and "=" in step[0] and step[0].split("=", 1)[0].startswith(STEP_VARIABLES):
                key, _, value = step.pop(0).partition("=")
                if value or key not in ("PIP_EXTRA_INDEX_URL",):
                    env[key] = value
                else:  # empty: none of the Dockerfile's, the host's pip settings stay
                    env.pop(key, None)
            if step[0] in SKIPPABLE:
                self.log.skipped.append(original)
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
            self.log.ran.append(original)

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
