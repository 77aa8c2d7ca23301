"""Give a checkpoint's unknown instructions their own, untrained embedding row.

    python -m recipes.unknown_prompt models/geco-metaworld-mt10 [TARGET]

``geco.encoders.to_separate_unknown``: the config's ``encoder.unknown_prompt`` becomes
``separate`` and one row (N(0, 1) from a fixed seed) is added for instructions outside the
checkpoint's list; known prompts and the null token embed exactly as in the source, so every known
prompt's actions are unchanged. Chosen by measurement (``benchmarks/metaworld/OOD.md``). The
model card is kept; TARGET defaults to rewriting the checkpoint in place.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from geco.checkpoint import load_config, load_state_dict, model_card, save_checkpoint
from geco.config import replace
from geco.encoders import to_separate_unknown


def convert(source: Path, target: Path) -> Path:
    """``source`` with its unknown-prompt row, saved to ``target`` (its card kept)."""
    cfg, state = to_separate_unknown(load_config(source), load_state_dict(source))
    cfg = replace(cfg, provenance={**cfg.provenance, "unknown_prompt": "separate"})
    card = source / "README.md"
    text = card.read_text() if card.is_file() else model_card(cfg)
    return save_checkpoint(target, cfg, state, text)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("source", type=Path, help="checkpoint folder")
    parser.add_argument("target", type=Path, nargs="?", help="output folder (default: source)")
    args = parser.parse_args(argv)
    print(convert(args.source, args.target or args.source))


if __name__ == "__main__":
    main()
