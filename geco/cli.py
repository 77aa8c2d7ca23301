"""The ``geco`` command: train, finetune, calibrate, infer, toy-data, collect, eval, ood.

``geco serve`` and ``geco score`` are aliases of the server's ``geco-serve`` and the client's
``geco-score``: the rest of the command line goes to them unchanged.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from importlib.metadata import entry_points

from pydantic import ValidationError

from geco.commands import sim, training
from geco.errors import GeCOError
from geco_client.errors import ClientError

#: The console script ``geco serve`` hands its arguments to (the geco_server package's).
SERVE_SCRIPT = "geco-serve"


def serve(argv: Sequence[str]) -> int:
    """``geco serve ARGS...``: the installed ``geco-serve`` console script with ARGS, found by
    its entry point (geco/ imports nothing of the server)."""
    found = list(entry_points(group="console_scripts", name=SERVE_SCRIPT))
    if not found:
        print(
            f"geco serve: error: the server is not installed (no {SERVE_SCRIPT!r} console "
            "script); install the geco-serve package, which provides geco_server",
            file=sys.stderr,
        )
        return 2
    server_main = found[0].load()
    code = server_main(list(argv))
    return code if isinstance(code, int) else int(code is not None)


@dataclass(frozen=True)
class Command:
    """One subcommand: its help line, the flags it takes, and what it runs."""

    help: str
    arguments: Callable[[argparse.ArgumentParser], None] | None
    run: Callable[[argparse.Namespace], None] | None


#: Every subcommand, in the order ``geco --help`` lists them. ``serve`` and ``score`` hand their
#: arguments on (their own ``--help`` is the other program's).
COMMANDS: dict[str, Command] = {
    "train": Command(
        "train a GeCO (or rectified-flow) policy on a dataset",
        training.train_arguments,
        training.run_train,
    ),
    "finetune": Command(
        "plug-and-play: turn a rectified-flow checkpoint into a GeCO field; or train a GeCO "
        "checkpoint on warm-start iterates too (--warm-fraction)",
        training.finetune_arguments,
        training.run_finetune,
    ),
    "calibrate": Command(
        "set OOD thresholds from held-out in-distribution episodes",
        training.calibrate_arguments,
        training.run_calibrate,
    ),
    "infer": Command(
        "plan on observations drawn from a dataset and report",
        training.infer_arguments,
        training.run_infer,
    ),
    "serve": Command(
        "serve the checkpoints of a model repository: HTTP + WebSocket on 8000, gRPC on 8001 "
        f"(the {SERVE_SCRIPT} command; see {SERVE_SCRIPT} --help)",
        None,
        None,
    ),
    "collect": Command(
        "Meta-World expert demonstrations with fresh layouts (successes only)",
        sim.collect_arguments,
        sim.run_collect,
    ),
    "eval": Command(
        "closed-loop Meta-World evaluation of a checkpoint or a policy server",
        sim.eval_arguments,
        sim.run_eval,
    ),
    "score": Command(
        "batch offline scoring of a recorded file on a server (see geco-score --help)",
        None,
        None,
    ),
    "ood": Command(
        "the OOD benchmark: per call and per episode, over task, layout, sensor and "
        "instruction shifts (--per-call: the paper's §4.3 per-call experiment)",
        sim.ood_arguments,
        sim.run_ood,
    ),
    "toy-data": Command(
        "write the toy multimodal dataset (for demos, tests)",
        training.toy_arguments,
        training.run_toy,
    ),
}


def build_parser(commands: Sequence[str] | None = None) -> argparse.ArgumentParser:
    """The ``geco`` parser; the flags of ``commands`` only (default: every command's), since
    building a command's flags imports what takes their values."""
    parser = argparse.ArgumentParser(prog="geco", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, command in COMMANDS.items():
        if command.arguments is None:
            sub.add_parser(name, help=command.help, add_help=False)
            continue
        parser_ = sub.add_parser(name, help=command.help, description=command.help)
        if commands is None or name in commands:
            command.arguments(parser_)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["serve"]:  # the server's own `geco-serve`
        return serve(argv[1:])
    if argv[:1] == ["score"]:  # batch offline scoring is the client's `geco-score`
        from geco_client.score import main as score_main

        return score_main(argv[1:])
    args = build_parser(argv[:1]).parse_args(argv)
    run = COMMANDS[args.command].run
    assert run is not None  # serve and score returned above
    try:
        run(args)
    except (GeCOError, ClientError, ValueError, ValidationError) as exc:
        print(f"geco {args.command}: error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
