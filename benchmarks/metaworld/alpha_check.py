"""Is α = 1.0 (no truncation) clearly worse at the served τ? One α-ablation model, retrained.

The full run's α table was evaluated at its τ* = 16, where every model stops after ~5 steps; the
α = 1.0 model (needing 9.6 NFE there) came within 0.012 of α = 0.8. This command recollects the
full run's demonstrations (same seeds), trains the GeCO field with α = ``--alpha`` on exactly the
full profile's data, backbone and budget (``lanes.train_all``), and evaluates it at K_max
``--k-max`` for each τ in ``--taus`` on the Table 1 layouts (50 episodes per task), for
comparison with the bundled α = 0.8 model's cells in ``INVESTIGATION.md``.

Usage: ``python -m benchmarks.metaworld.alpha_check [--alpha 1.0] [--taus 2,16] [--out DIR]``
(about 15 minutes on 2 cores: one training lane, then two evaluation processes).
"""

from __future__ import annotations

import argparse
import shlex
import sys
import time
from dataclasses import replace
from pathlib import Path

import torch

from benchmarks.metaworld.run import Runner
from geco.sim.collect import collect
from geco.sim.evaluate import EvalPool
from recipes.lanes import train_all
from recipes.metaworld_profiles import FULL, QUICK


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawTextHelpFormatter
    )
    parser.add_argument("--alpha", type=float, default=1.0)
    parser.add_argument("--taus", default="2,16", help="comma list of τ")
    parser.add_argument("--k-max", type=int, default=20)
    parser.add_argument("--out", default="runs/metaworld-alpha-check")
    parser.add_argument("--resume", action="store_true", help="reuse data, model, evaluations")
    parser.add_argument("--quick", action="store_true", help="smoke-test sizes (~15 s)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    p = replace(FULL, alphas=(args.alpha,))
    if args.quick:
        p = replace(QUICK, alphas=(args.alpha,), tasks=QUICK.tasks[:1], demos=4, train_steps=200,
                    episodes=2, episode_steps=40)  # fmt: skip
    name = f"geco-alpha{args.alpha:g}"
    out = Path(args.out)
    command = "python -m benchmarks.metaworld.alpha_check " + shlex.join(sys.argv[1:])
    started = time.perf_counter()
    data = out / "data" / "train"
    if not (args.resume and (data / "dataset.json").is_file()):
        collect(p.tasks, p.demos, data, seed=0, workers=p.workers)
    trained = train_all(p, data, out, command, only={name})[name]
    pool = EvalPool(p.workers) if p.workers > 1 else None
    try:
        runner = Runner(p, out, pool, args.resume)
        taus = [float(t) for t in args.taus.split(",")]
        rows = [(tau, runner.eval(f"{name}-k{args.k_max}-tau{tau:g}", name, p.episodes,
                                  args.k_max, tau)) for tau in taus]  # fmt: skip
    finally:
        if pool is not None:
            pool.close()
    lines = [
        f"α = {args.alpha:g}, K_max {args.k_max}, {p.episodes} episodes per task; `{command}`, "
        f"{time.perf_counter() - started:.0f} s (training {trained['seconds']} s).",
        "",
        "| τ | success | mean NFE | converged calls | " + " | ".join(p.tasks) + " |",
        "|---:|---:|---:|---:|" + "---:|" * len(p.tasks),
    ]
    for tau, s in rows:
        m = s["mean"]
        per_task = " | ".join(f"{s['per_task'][t]['success']:.2f}" for t in p.tasks)
        lines.append(
            f"| {tau:g} | {m['success']:.3f} | {m['mean_nfe']:.2f} | "
            f"{m['converged_fraction']:.2f} | {per_task} |"
        )
    text = "\n".join(lines) + "\n"
    (out / "alpha.md").write_text(text)
    print(text)


if __name__ == "__main__":
    main()
