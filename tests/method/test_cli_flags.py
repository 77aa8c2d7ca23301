"""The ``geco`` command's flags: generated from the objects that take their values, the same
flags and defaults as the hand-written parser had (``fixtures/cli_flags.json``), and no torch
for ``geco --help`` or ``geco score``."""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from geco.cli import COMMANDS, build_parser
from geco.config import EncoderConfig
from geco.flags import Flags

pytestmark = pytest.mark.timeout(120)

ROOT = Path(__file__).resolve().parents[2]
#: Every flag of every command as the hand-written parser declared it.
BEFORE: dict[str, dict[str, dict[str, Any]]] = json.loads(
    (Path(__file__).parent / "fixtures" / "cli_flags.json").read_text()
)
#: Flags whose parser default was ``None`` meaning "the config's default", now that default.
SHOWN_DEFAULTS = {
    ("train", "--image-channels"): ",".join(map(str, EncoderConfig().image_channels)),
}


def _actions(parser: argparse.ArgumentParser) -> dict[str, dict[str, argparse.Action]]:
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return {
        name: {
            (a.option_strings[0] if a.option_strings else a.dest): a
            for a in command._actions
            if not isinstance(a, argparse._HelpAction)
        }
        for name, command in sub.choices.items()
    }


def test_every_command_keeps_its_flags_and_defaults() -> None:
    now = _actions(build_parser())
    assert set(now) == set(BEFORE)
    for command, flags in BEFORE.items():
        assert set(now[command]) == set(flags), command
        for flag, was in flags.items():
            action = now[command][flag]
            where = f"geco {command} {flag}"
            assert (action.nargs != 0) == was["takes_value"], where
            assert action.required == was["required"], where
            assert isinstance(action, argparse._AppendAction) == was["repeatable"], where
            assert (sorted(action.choices) if action.choices else None) == was["choices"], where
            if was["takes_value"]:
                expected = SHOWN_DEFAULTS.get((command, flag), was["default"])
                assert action.default == expected, where
            else:  # a switch: off unless given, whichever way it stores
                assert action.const != action.default, where


def test_defaults_come_from_the_configs() -> None:
    """A default changed in the config is the flag's default: nothing repeats it."""
    from geco.training import TrainConfig

    flags = _actions(build_parser(["train"]))["train"]
    assert flags["--steps"].default == TrainConfig.model_fields["steps"].default
    assert flags["--embed-dim"].default == EncoderConfig.model_fields["embed_dim"].default
    assert "(default 2000)" in (flags["--steps"].help or "")


def test_a_command_builds_only_its_own_flags() -> None:
    parser = build_parser(["toy-data"])
    flags = _actions(parser)
    assert "--episodes-per-label" in flags["toy-data"]
    assert flags["train"] == {}
    assert set(COMMANDS) == set(flags)


def test_flags_turn_back_into_the_source_arguments() -> None:
    parser = argparse.ArgumentParser()
    group = Flags(EncoderConfig, "embed_dim shared_image_encoder image_channels prompt_encoder")
    group.add_to(parser)
    args = parser.parse_args(["--no-shared-image-encoder", "--image-channels", "8,16"])
    values = group.values(args)
    assert values == {
        "embed_dim": 128,
        "shared_image_encoder": False,
        "image_channels": (8, 16),
        "prompt_encoder": "table",
    }
    EncoderConfig(**values)
    with pytest.raises(SystemExit):
        parser.parse_args(["--prompt-encoder", "bogus"])
    bad = parser.parse_args(["--image-channels", "8,x"])
    with pytest.raises(ValueError, match="--image-channels must be a comma list of int"):
        group.values(bad)
    with pytest.raises(TypeError, match="no field"):
        Flags(EncoderConfig, "embed_dim nope").add_to(argparse.ArgumentParser())


def _modules_after(argv: list[str]) -> list[str]:
    """The modules a fresh interpreter holds after ``geco ARGV`` (a ``--help`` exits)."""
    code = (
        "import sys\n"
        "from geco.cli import main\n"
        "try:\n"
        f"    main({argv!r})\n"
        "except SystemExit:\n"
        "    pass\n"
        "print('MODULES', ' '.join(sorted(sys.modules)))\n"
    )
    paths = [str(ROOT), str(ROOT / "server"), str(ROOT / "client")]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(paths)}
    run = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=60
    )
    assert run.returncode == 0, run.stderr
    line = next(x for x in run.stdout.splitlines() if x.startswith("MODULES "))
    return line.split()[1:]


@pytest.mark.parametrize("argv", [["--help"], ["score", "--help"]])
def test_help_and_score_import_no_torch(argv: list[str]) -> None:
    modules = _modules_after(argv)
    assert "geco.cli" in modules
    assert "torch" not in modules
