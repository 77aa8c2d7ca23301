"""The Dockerfile and ``.dockerignore`` as data: instructions by stage, Docker's variable
substitution, ENV pairs, exec-form arrays, and the build context ``.dockerignore`` leaves."""

from __future__ import annotations

import json
import os
import re
import shlex
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path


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
