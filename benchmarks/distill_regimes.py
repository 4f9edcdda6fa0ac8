"""Distillation with more regimes, on several draws of the demonstrations.

The study's 5-regime cart-pole/iLQR policies reach > 95 % on the study's draw of the 50
demonstrations only (README). This refits the study's model (``distill.FULL`` with
``num_states`` replaced; fit seeds 0, 1, 2, 50 evaluation rollouts at evaluation seed 1) with
K regimes on each demonstration draw: seed 0 is the committed
``results/distill/demos/<expert>-<system>.npz``; another seed is read from
``<demos-dir>/demos-seed<seed>/<expert>-<system>.npz``, and made by the expert (the study's
``DEMOS`` with that seed) when missing: SAC needs only the shipped actor, iLQR the
``[experts]`` extra.

    .venv/bin/python benchmarks/distill_regimes.py --regimes 7 9 --demo-seeds 1 2 0
    .venv/bin/python benchmarks/distill_regimes.py --system pendulum --expert sac --regimes 5 7
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import numpy as np

import hybrid_ppl as hp
from hybrid_ppl.experiments import distill
from hybrid_ppl.experts import DEMOS

hp.enable_x64()


def demos(system: str, expert: str, seed: int, directory: Path) -> hp.envs.Dataset:
    """The demonstrations of draw ``seed`` (0: the study's, committed)."""
    if seed == 0:
        return hp.envs.Dataset.load(Path("results/distill/demos") / f"{expert}-{system}.npz")
    path = directory / f"demos-seed{seed}" / f"{expert}-{system}.npz"
    if not path.exists():
        made = distill._expert(expert).demonstrations(
            system, dataclasses.replace(DEMOS, seed=seed))
        path.parent.mkdir(parents=True, exist_ok=True)
        (made[0] if isinstance(made, tuple) else made).save(path)
    return hp.envs.Dataset.load(path)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--regimes", type=int, nargs="+", default=[7, 9])
    ap.add_argument("--demo-seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--system", default="cartpole", choices=distill.SYSTEMS)
    ap.add_argument("--expert", default="ilqr", choices=distill.EXPERTS)
    ap.add_argument("--family", default="polynomial")
    ap.add_argument("--demos-dir", type=Path, default=Path("/tmp/dagger"))
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    system, expert = args.system, args.expert
    umax = float(hp.envs.get_system(system).Params().umax)
    rows = []
    print("| setting | regimes | demo seed | successes of 50, fit seeds 0, 1, 2 | mean | "
          "best objective (seed: successes) | fit + eval s |\n|---|---|---|---|---|---|---|")
    for K in args.regimes:
        protocol = dataclasses.replace(distill.FULL, num_states=K)
        s = distill.spec(system, args.family, protocol)
        for seed in args.demo_seeds:
            obs, act = distill.observed(demos(system, expert, seed, args.demos_dir), system,
                                        protocol.observation, protocol.num_demos)
            t0 = time.perf_counter()
            runs, _, best = distill._fit_seeds(s, obs, act, system, protocol, umax)
            ok = [r["successes"] for r in runs]
            print(f"| {system}/{expert} | {K} | {seed} | {', '.join(map(str, ok))} | "
                  f"{np.mean(ok):.1f} | {runs[best]['seed']}: {ok[best]} | "
                  f"{time.perf_counter() - t0:.0f} |",
                  flush=True)
            rows.append({"system": system, "expert": expert, "regimes": K, "demo_seed": seed,
                         "family": args.family, "successes": ok,
                         "objectives": [r["objective"] for r in runs], "best": best})
            if args.json:
                Path(args.json).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
