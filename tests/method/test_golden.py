"""Golden outputs of the bundled checkpoints: a fixed observation and seed give the stored
actions (within 1e-5), NFE, convergence, residual norms and OOD flag, in-process, for every
kind of call: cold, warm (``prev_actions``) and warm with a held prefix (``inference_delay``).

A change to the method, the sampler, the checkpoint format or the normalisation that moves an
answer fails here. If the change is meant to move them, regenerate the file with
``tests/method/golden/make_golden.py`` and say so.
"""

from __future__ import annotations

import json
from functools import cache
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from geco.policy import GeCOPolicy, PolicyRequest

ROOT = Path(__file__).resolve().parents[2]
GOLDEN = json.loads((Path(__file__).parent / "golden" / "golden.json").read_text())
CASES = GOLDEN["cases"]


@cache
def policy(model: str) -> GeCOPolicy:
    return GeCOPolicy.from_checkpoint(ROOT / "models" / model)


def _input(policy: GeCOPolicy, obs: dict[str, Any]) -> dict[str, Any]:
    features = {f.key: f for f in policy.cfg.observation.features}
    out: dict[str, Any] = {}
    for k, v in obs.items():
        if features[k].kind == "state":
            out[k] = np.asarray(v, dtype=np.float32)
        elif features[k].kind == "image":  # described: mid-grey or seeded noise (make_golden)
            shape = features[k].shape
            if "fill" in v:
                out[k] = np.full(shape, v["fill"], dtype=np.uint8)
            else:
                out[k] = np.random.default_rng(v["noise_seed"]).integers(
                    0, 256, size=shape, dtype=np.uint8
                )
        else:
            out[k] = v
    return out


def test_every_bundled_model_has_golden_cases() -> None:
    bundled = {p.parent.name for p in (ROOT / "models").glob("*/config.json")}
    assert {case["model"] for case in CASES} == bundled


@pytest.mark.parametrize("case", CASES, ids=[f"{c['model']}-{c['case']}" for c in CASES])
def test_golden_output(case: dict[str, Any]) -> None:
    p = policy(case["model"])
    prev = case.get("prev_actions")
    request = PolicyRequest(
        _input(p, case["observation"]),
        seed=case["seed"],
        prev_actions=None if prev is None else np.asarray(prev, dtype=np.float32),
        inference_delay=case.get("inference_delay", 0),
    )
    (out,) = p.infer([request])
    assert out.warm_started == (prev is not None)
    expected = case["expected"]
    assert (out.nfe, out.converged, out.ood) == (
        expected["nfe"],
        expected["converged"],
        expected["ood"],
    )
    np.testing.assert_allclose(out.actions, expected["actions"], rtol=0, atol=GOLDEN["tolerance"])
    np.testing.assert_allclose(out.residual_norms, expected["residual_norms"], rtol=1e-4)
    assert out.ood_score == pytest.approx(expected["ood_score"], rel=1e-4)
    assert out.actions.shape == (p.cfg.action.horizon, p.cfg.action.dim)
