"""Bundle the camera policy of a ``python -m benchmarks.metaworld.camera`` run as
``models/geco-metaworld-mt10-camera``: its fine-tuned checkpoint, with the model card written
from the run's ``results.json``, if it reaches :data:`BUNDLE_SUCCESS` on raw frames.

    python -m recipes.camera_bundle runs/camera-full [--target models/geco-metaworld-mt10-camera]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from geco.checkpoint import load_config, load_state_dict, save_checkpoint
from geco.config import GeCOConfig
from geco.config import replace as replace_config
from recipes.camera_profiles import DEFAULT_QUALITY, Profile

ROOT = Path(__file__).resolve().parents[1]
BUNDLE_SUCCESS = 0.7  # the mean success on raw frames a camera policy needs to be bundled
BUNDLE = ROOT / "models" / "geco-metaworld-mt10-camera"


def profile_of(report: dict[str, Any]) -> Profile:
    """The run's profile, as ``results.json`` records it (lists back to tuples)."""
    fields = report["profile"]
    return Profile(**{k: tuple(v) if isinstance(v, list) else v for k, v in fields.items()})


def bundle(p: Profile, out: Path, report: dict[str, Any], target: Path = BUNDLE) -> str:
    """Copy the checkpoint to ``target`` with its model card, if it reaches
    :data:`BUNDLE_SUCCESS` on raw frames; returns what it did."""
    success = report["evals"]["tuned-raw"]["mean"]["success"]
    if success < BUNDLE_SUCCESS:
        return f"not bundled: mean success {success:.3f} < {BUNDLE_SUCCESS}"
    source = out / "checkpoints" / "tuned"
    provenance = dict(load_config(source).provenance)
    data = Path(str(provenance.get("data", "")))
    if data.is_absolute() and data.is_relative_to(ROOT):
        provenance["data"] = str(data.relative_to(ROOT))
    provenance["command"] = report["command"]
    cfg = replace_config(load_config(source), provenance=provenance)
    save_checkpoint(target, cfg, load_state_dict(source), model_card_text(p, cfg, report))
    return f"bundled as {target} (mean success {success:.3f})"


def model_card_text(p: Profile, cfg: GeCOConfig, report: dict[str, Any]) -> str:
    evals = report["evals"]
    raw, jpeg = evals["tuned-raw"], evals.get(f"tuned-jpeg{DEFAULT_QUALITY}")
    trained = evals.get("camera-raw")
    rows = [f"| {t} | {raw['per_task'][t]['success']:.2f} | "
            f"{raw['per_task'][t]['mean_nfe']:.2f} | "
            f"{evals['state']['per_task'][t]['success']:.2f} |" for t in p.tasks]  # fmt: skip
    image = f"observation/images/{p.camera}"
    lines = [
        f"# {cfg.name} (version {cfg.version})",
        "",
        "A GeCO policy for the ten Meta-World MT10 tasks that sees the scene through **one "
        f"camera** (`{p.camera}`, {p.image_size} × {p.image_size}) and the robot's "
        "**proprioception** only — no object or goal positions. Built by "
        "`benchmarks/metaworld/camera.py` (see `benchmarks/metaworld/CAMERA.md`).",
        "",
        "## Inputs",
        "",
        "- `observation/state`: float32 [4] — hand xyz and gripper opening (the first four "
        "entries of Meta-World's 39-D observation)",
        f"- `{image}`: uint8 [{p.image_size}, {p.image_size}, 3] — Meta-World's "
        f"`{p.camera}` camera rendered offscreen **without shadows or reflections** "
        "(`geco_client.sim.camera.render`; the frames it was trained on), raw or as JPEG/PNG bytes",
        "- `prompt`: one of the ten MT10 instructions",
        "",
        "## Outputs",
        "",
        f"- `actions`: float32 [{cfg.action.horizon}, {cfg.action.dim}] in robot units; "
        f"execute {cfg.action.steps_per_call} before replanning",
        "",
        "## Sampler defaults and OOD",
        "",
        f"- K_max {cfg.sampler.max_steps}, τ {cfg.sampler.tolerance}",
        *_ood_card_lines(p, report),
        "",
        "## Evaluation",
        "",
        f"{p.episodes} episodes per task on the Table 1 layouts (seed 0), at most "
        f"{p.episode_steps} steps, a frame rendered at each planning call:",
        "",
        "| task | success | mean NFE | state policy (same layouts) |",
        "|---|---:|---:|---:|",
        *rows,
        f"| **mean** | **{raw['mean']['success']:.3f}** | {raw['mean']['mean_nfe']:.2f} | "
        f"{evals['state']['mean']['success']:.3f} |",
        "",
    ]
    full = evals.get(f"tuned-jpeg{DEFAULT_QUALITY}-444")
    if jpeg is not None:
        lines += [f"Through JPEG at quality {DEFAULT_QUALITY} (geco_client's default, 4:2:0 "
                  f"chroma): success {jpeg['mean']['success']:.3f}"
                  + (f"; without chroma subsampling (4:4:4): {full['mean']['success']:.3f}"
                     if full is not None else "")
                  + f" ({flips(report, f'tuned-jpeg{DEFAULT_QUALITY}')} against raw "
                  "frames); PNG is lossless, so it keeps the raw rate. "
                  "`benchmarks/metaworld/CAMERA.md` has the other qualities and the OOD score "
                  "under a lighting shift.", ""]  # fmt: skip
    if trained is not None:
        lines += [f"Training: {p.steps} steps, then {p.finetune_steps} steps with half the "
                  f"frames through JPEG at a quality drawn from {list(p.jpeg_augment)} "
                  f"(`geco train/finetune --image-jpeg`); before that fine-tune it reached "
                  f"{trained['mean']['success']:.3f} on raw frames "
                  f"({flips(report, 'tuned-raw')} for the fine-tuned one).", ""]  # fmt: skip
    lines += [
        "## The robot side",
        "",
        "A robot sends the 4-D proprioceptive state and the frame it renders at each planning "
        "call. In MuJoCo, `geco-robot URL --model " + cfg.name + " [--image-encoding jpeg]` "
        "and `geco eval --server URL` build exactly that from the served metadata "
        "(`geco_client.sim.views`), rendering only at planning calls.",
        *_warm_card_lines(p, report),
        "",
        "## Rebuild",
        "",
        "```bash",
        "make model-geco-metaworld-mt10-camera",
        "```",
        "",
        "## Provenance",
        "",
        *[f"- {k}: {v}" for k, v in sorted(cfg.provenance.items())],
    ]
    return "\n".join(lines) + "\n"


def _warm_card_lines(p: Profile, report: dict[str, Any]) -> list[str]:
    """How warm-started replanning (what the OOD calibration ran) compares with the cold
    evaluation on the same layouts."""
    ood = report.get("ood")
    cold = report.get("cold_on_ood_layouts")
    if ood is None or cold is None:
        return []
    warm = ood["success"]["none"]
    line = (f"Warm-started replanning (`--warm-start`), which the OOD calibration ran, reached "
            f"{warm:.3f} on the first {p.ood_episodes} layouts per task, against {cold:.3f} "
            "replanning cold on the same layouts")  # fmt: skip
    if warm < cold:
        line += ("; this field was not fine-tuned for warm starts (`geco "
                 "finetune --warm-fraction`), so replan cold for the success above, knowing the "
                 "episode test's false-alarm rate was calibrated warm")  # fmt: skip
    return ["", line + "."]


def _ood_card_lines(p: Profile, report: dict[str, Any]) -> list[str]:
    """What the served OOD score and episode test catch (``ood_stage``), for the card."""
    ood = report.get("ood")
    if ood is None:
        return []
    test, auroc = ood["per_episode"]["episode test (contrast)"], ood["per_call_auroc"]["contrast"]
    shifts = [s for s in p.ood_shifts if s in test]
    caught = ", ".join(f"{s} {100 * test[s]['stopped']:.0f} %" for s in shifts)
    return [
        f"- OOD: the contrast score and the episode test (`geco ood --write`, calibrated on "
        f"{p.ood_calibration} warm-started episodes per task, unknown instructions on their own "
        f"untrained embedding row); in testing it stopped {100 * test['none']['stopped']:.1f} % "
        f"of ID episodes and, by shift, {caught}; per-call AUROC "
        + ", ".join(f"{s} {auroc[s]:.3f}" for s in shifts)
        + " (`benchmarks/metaworld/CAMERA.md`).",
    ]


def flips(report: dict[str, Any], name: str) -> str:
    f = report["paired"].get(name)
    if f is None:
        return "no paired comparison"
    return f"{f['lost']} episodes lost, {f['gained']} gained, McNemar p = {f['p']}"


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("run", type=Path, help="the camera run's --out folder")
    parser.add_argument("--target", type=Path, default=BUNDLE)
    args = parser.parse_args(argv)
    report = json.loads((args.run / "results.json").read_text())
    print(bundle(profile_of(report), args.run, report, args.target))


if __name__ == "__main__":
    main()
