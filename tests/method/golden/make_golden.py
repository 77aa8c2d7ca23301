"""Regenerate ``golden.json``: what the bundled checkpoints answer for fixed observations and
seeds, in-process (``GeCOPolicy.from_checkpoint``, the CPU, float32).

    .venv/bin/python tests/method/golden/make_golden.py [MODEL ...]

(with MODEL names: only those models' cases are recomputed, the others kept as they are).

Run it only when a change to the method or a checkpoint is meant to change the answers, and
say so in the commit: ``tests/method/test_golden.py`` compares against the file it writes.

Each case is one planning call at the checkpoint's own sampler defaults (K_max, τ): the
model's neutral observation (the mean state of its normalisation statistics and its first
prompt, as the server's warm-up uses) and an observation drawn from a seeded generator (the
mean plus half a standard deviation of noise per dimension, another prompt); then, for each
call kind that starts elsewhere, a warm replan of each (``prev_actions``: that cold call's
actions after ``steps_per_call``) and one holding a committed prefix (``inference_delay`` 2),
at the warm start's own defaults, its probe row included where the model has one. A case whose
residual norm comes within ``MARGIN`` of τ, or whose OOD score within ``MARGIN`` of the
threshold, is refused: its NFE or flag could flip on rounding, so pick another seed.
"""

from __future__ import annotations

import json
import re
import sys
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[3]
GOLDEN = Path(__file__).with_name("golden.json")
#: (model folder under models/, case name, observation seed or None for neutral, prompt
#: index, sampler seed).
CASES = [
    ("geco-metaworld-mt10", "neutral", None, 0, 0),
    ("geco-metaworld-mt10", "seeded", 20240, 3, 7),
    ("toy-multimodal", "neutral", None, 0, 0),
    ("toy-multimodal", "seeded", 20240, 2, 7),
    ("geco-metaworld-mt10-camera", "neutral", None, 0, 0),
    ("geco-metaworld-mt10-camera", "seeded", 20240, 3, 7),
]
#: Warm cases: (case name, the cold case whose tail is prev_actions, inference_delay).
WARM_CASES = [("warm", "seeded", 0), ("warm_prefix", "neutral", 2)]
MARGIN = 1e-3  # relative


def observation(cfg: Any, seed: int | None, prompt: int) -> dict[str, Any]:
    """A JSON-able observation: every state feature as a list of float32 values, the prompt."""
    obs: dict[str, Any] = {}
    for feature in cfg.observation.features:
        if feature.kind == "state":
            stats = cfg.normalization.state[feature.key]
            state = np.asarray(stats.mean, dtype=np.float64)
            if seed is not None:
                noise = np.random.default_rng(seed).standard_normal(state.shape)
                state = state + 0.5 * np.asarray(stats.std) * noise
            obs[feature.key] = [float(v) for v in state.astype(np.float32)]
        elif feature.kind == "prompt":
            obs[feature.key] = cfg.observation.prompts[prompt]
        else:  # an image, by description: mid-grey (neutral) or seeded uint8 noise
            obs[feature.key] = {"fill": 128} if seed is None else {"noise_seed": seed}
    return obs


def image(cfg: Any, key: str, described: dict[str, int]) -> np.ndarray:
    """The uint8 image a golden observation describes (``fill`` or ``noise_seed``)."""
    shape = next(f.shape for f in cfg.observation.features if f.key == key)
    if "fill" in described:
        return np.full(shape, described["fill"], dtype=np.uint8)
    rng = np.random.default_rng(described["noise_seed"])
    return rng.integers(0, 256, size=shape, dtype=np.uint8)


def as_input(cfg: Any, obs: dict[str, Any]) -> dict[str, Any]:
    """The JSON observation as the policy takes it (float32 arrays)."""
    kinds = {f.key: f.kind for f in cfg.observation.features}
    out: dict[str, Any] = {}
    for k, v in obs.items():
        if kinds[k] == "state":
            out[k] = np.asarray(v, dtype=np.float32)
        else:
            out[k] = image(cfg, k, v) if kinds[k] == "image" else v
    return out


def check_margins(where: str, out: Any, tau: float, threshold: float | None) -> None:
    """Refuse a case whose NFE or flag could flip on rounding (see the module's docstring)."""
    for norm in out.residual_norms:
        if abs(norm - tau) < MARGIN * tau:
            raise SystemExit(f"{where}: a norm {norm} is within {MARGIN:g} of τ {tau}")
    if threshold is not None and abs(out.ood_score - threshold) < MARGIN * abs(threshold):
        raise SystemExit(f"{where}: OOD score {out.ood_score} is at the threshold")


def case(model: str, name: str, obs: dict[str, Any], seed: int, out: Any) -> dict[str, Any]:
    return {
        "model": model,
        "case": name,
        "observation": obs,
        "seed": seed,
        "expected": {
            "actions": out.actions.tolist(),
            "nfe": out.nfe,
            "converged": out.converged,
            "ood_score": out.ood_score,
            "ood": out.ood,
            "residual_norms": list(out.residual_norms),
        },
    }


def main() -> None:
    sys.path.insert(0, str(ROOT))
    from geco.policy import GeCOPolicy, PolicyRequest

    only = set(sys.argv[1:])
    kept = json.loads(GOLDEN.read_text())["cases"] if only and GOLDEN.is_file() else []
    old = {(c["model"], c["case"]): c for c in kept}
    cases = []
    for model, name, obs_seed, prompt, seed in CASES:
        if only and model not in only:
            cases.append(old[(model, name)])
            continue
        policy = GeCOPolicy.from_checkpoint(ROOT / "models" / model)
        cfg = policy.cfg
        obs = observation(cfg, obs_seed, prompt)
        (out,) = policy.infer([PolicyRequest(as_input(cfg, obs), seed=seed)])
        check_margins(f"{model}/{name}", out, cfg.sampler.tolerance, cfg.ood.score_threshold)
        cases.append(case(model, name, obs, seed, out))
        print(f"{model}/{name}: nfe {out.nfe}, converged {out.converged}, ood {out.ood}")
    for model in dict.fromkeys(m for m, *_ in CASES):
        if only and model not in only:
            cases += [old[(model, name)] for name, _, _ in WARM_CASES]
            continue
        policy = GeCOPolicy.from_checkpoint(ROOT / "models" / model)
        cfg = policy.cfg
        ws = cfg.sampler.warm_start
        tau = ws.tolerance if ws.tolerance is not None else cfg.sampler.tolerance
        threshold = ws.ood.score_threshold if ws.ood is not None else None
        cold = {c["case"]: c for c in cases if c["model"] == model}
        for name, source, delay in WARM_CASES:
            base = cold[source]
            prev = np.asarray(base["expected"]["actions"], dtype=np.float32)
            prev = prev[cfg.action.steps_per_call :]
            request = PolicyRequest(
                as_input(cfg, base["observation"]),
                seed=base["seed"],
                prev_actions=prev,
                inference_delay=delay,
            )
            (out,) = policy.infer([request])
            check_margins(f"{model}/{name}", out, tau, threshold)
            entry = case(model, name, base["observation"], base["seed"], out)
            entry["prev_actions"] = prev.tolist()
            entry["inference_delay"] = delay
            cases.append(entry)
            print(f"{model}/{name}: nfe {out.nfe}, ood score {out.ood_score:.4f}, ood {out.ood}")
    text = json.dumps({"tolerance": 1e-5, "cases": cases}, indent=1)
    # One line per innermost list of numbers (an action row, a state, the norms).
    text = re.sub(
        r"\[\s*([-0-9.e,\s]+?)\s*\]", lambda m: "[" + re.sub(r"\s+", " ", m[1]) + "]", text
    )
    GOLDEN.write_text(text + "\n")
    print(f"wrote {GOLDEN}")


if __name__ == "__main__":
    main()
