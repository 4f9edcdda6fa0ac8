"""The noise-free simulator on the study's test set and on independent test sets of its size.

``sysid.simulator``: from every test state, the system's deterministic step with the recorded
actions. Its error is the process noise's (and, in the joint spaces, the angle wraps the noise
decides). Per task and horizon: on the study's test set (seed 1), the median / min / max over
``--test-sets`` independent test sets (5 x 250, seeds ``100 + j``, those of bench_testsets.py),
and the paper's rAR-HMM. Where the paper is below the simulator's range, its number is below what
the true dynamics score on test sets of this protocol.

    .venv/bin/python benchmarks/bench_simulator.py --test-sets 20
"""

from __future__ import annotations

import argparse
import time

import numpy as np

import hybrid_ppl as hp
from hybrid_ppl.experiments import figures, sysid

hp.enable_x64()


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--tasks", nargs="+", default=list(sysid.TASKS))
    ap.add_argument("--test-sets", type=int, default=20)
    args = ap.parse_args()
    protocol, paper = sysid.FULL, figures.paper()["nmse"]
    for task in args.tasks:
        t, t0 = sysid.TASKS[task], time.perf_counter()
        study = sysid.simulator(task, protocol)["test"]
        sets = [sysid.simulator(task, protocol, hp.envs.random_rollouts(
            t.env, seed=100 + j, num_rollouts=protocol.num_test, num_steps=protocol.test_steps,
            observation=t.observation))["test"] for j in range(args.test_sets)]
        ref = paper.get(task, {}).get("rAR-HMM", {})
        print(f"\n### {task}: noise-free simulator, {args.test_sets} independent test sets "
              f"({time.perf_counter() - t0:.0f} s)\n| h | study's test set | median | min | max "
              "| paper's rAR-HMM |\n|---|---|---|---|---|---|")
        for h in map(str, t.horizons):
            v = np.array([s[h] for s in sets])
            paper_h = f"{ref[h]:.2g}" if h in ref else "-"
            print(f"| {h} | {study[h]:.2g} | {np.median(v):.2g} | {v.min():.2g} | {v.max():.2g} "
                  f"| {paper_h} |")


if __name__ == "__main__":
    main()
