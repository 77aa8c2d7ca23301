"""In-process compute of a warm call with and without the contrast score's cold probe row.

    python -m benchmarks.metaworld.probe_cost [--rounds 6]

The bundled model, one torch thread, batch 1: 64 consecutive drawer-open observations (the
robot holding still), each warm-started from the tail of its own cold plan, answered by the
shipped config (``ood_score: contrast``, a 3-step probe) and by ``ood_score: first_residual``
(no probe), the two alternating round by round. Prints p50 and mean ms per call and the action
row's NFE. The served cost is larger (``benchmarks/serving/warm_latency.py --models``).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from geco.config import replace
from geco.policy import GeCOPolicy, PolicyRequest
from geco.sim.envs import TaskEnv, observation

ROOT = Path(__file__).resolve().parents[2]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rounds", type=int, default=6)
    args = parser.parse_args()
    import torch

    torch.set_num_threads(1)
    shipped = GeCOPolicy.from_checkpoint(ROOT / "models" / "geco-metaworld-mt10")
    plain = replace(shipped.cfg, sampler={"warm_start": {"ood_score": "first_residual"}})
    policies = {
        "contrast (3-step probe)": shipped,
        "first_residual (no probe)": GeCOPolicy(plain, shipped.model),
    }
    env = TaskEnv("drawer-open-v3")
    state = env.reset(1_000_001)
    observations = []
    for _ in range(64):
        observations.append(observation(state, "drawer-open-v3"))
        state, _ = env.step(np.zeros(4))
    tails = [out.actions[8:] for out in shipped.infer(
        [PolicyRequest(o, seed=i) for i, o in enumerate(observations)]
    )]  # fmt: skip
    seconds: dict[str, list[float]] = {name: [] for name in policies}
    nfe: dict[str, list[int]] = {name: [] for name in policies}
    for _ in range(args.rounds):
        for name, policy in policies.items():
            for i, obs in enumerate(observations):
                started = time.perf_counter()
                (out,) = policy.infer([PolicyRequest(obs, seed=i, prev_actions=tails[i])])
                seconds[name].append(time.perf_counter() - started)
                nfe[name].append(out.nfe)
    for name, values in seconds.items():
        ms = np.array(values) * 1e3
        print(
            f"{name}: {len(ms)} calls, p50 {np.median(ms):.2f} ms, mean {ms.mean():.2f} ms, "
            f"NFE {np.mean(nfe[name]):.2f}"
        )


if __name__ == "__main__":
    main()
