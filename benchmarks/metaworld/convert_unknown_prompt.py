"""Give a checkpoint's unknown instructions their own, untrained embedding row (issue 15).

    python benchmarks/metaworld/convert_unknown_prompt.py models/geco-metaworld-mt10 [TARGET]

``geco.encoders.to_separate_unknown``: the config's ``encoder.unknown_prompt`` becomes
``separate`` and one row (N(0, 1) from a fixed seed) is added for instructions outside the
checkpoint's list; known prompts and the null token embed exactly as before, so every known
prompt's actions are unchanged. Chosen by measurement (``benchmarks/metaworld/OOD.md``). The
model card is kept; TARGET defaults to rewriting the checkpoint in place.
"""

from __future__ import annotations

import sys
from pathlib import Path

from geco.checkpoint import load_config, load_state_dict, model_card, save_checkpoint
from geco.config import replace
from geco.encoders import to_separate_unknown


def main() -> None:
    source = Path(sys.argv[1])
    target = Path(sys.argv[2]) if len(sys.argv) > 2 else source
    cfg, state = to_separate_unknown(load_config(source), load_state_dict(source))
    cfg = replace(cfg, provenance={**cfg.provenance, "unknown_prompt": "separate"})
    card = source / "README.md"
    text = card.read_text() if card.is_file() else model_card(cfg)
    print(save_checkpoint(target, cfg, state, text))


if __name__ == "__main__":
    main()
