"""Neural baselines on the 24-split protocol: fit wall time, compile time and test NMSE.

One task (env x observation space): 24 splits of 10 rollouts drawn from a pool of 25
(``hp.envs.splits(25, 10, 24, seed=0)``), test set of 5 fresh rollouts of 250 steps (the
seeds of ``hybrid_ppl.experiments.sysid``: pool 0, test 1); every size of every
family is fitted on all 24 splits in one compiled program (``spec.fit_many``). Prints one row per
(family, size): fit wall time (including compilation), compile time, steps run (mean over
splits), test NMSE (mean over splits) at the task's horizons, and the load average.

    .venv/bin/python benchmarks/bench_baselines.py --env pendulum --obs trig \
        [--families FNN RNN LSTM] [--sizes 32 64] [--set num_steps=500 target=next] [--json f]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import jax
import numpy as np

import hybrid_ppl as hp
from hybrid_ppl.baselines import neural

hp.enable_x64()

GRID = {"FNN": (16, 32, 64, 128, 256, 512), "RNN": (16, 32, 64, 128, 256),
        "LSTM": (16, 32, 64, 128)}
HORIZONS = {"ball": (1, 20, 40, 60, 80, 100)}

_compile_s = [0.0]


def _on_event(name, secs, **_):
    if name.startswith("/jax/core/compile/"):
        _compile_s[0] += secs


jax.monitoring.register_event_duration_secs_listener(_on_event)


def _value(s: str):
    for cast in (int, float):
        try:
            return cast(s)
        except ValueError:
            pass
    return s


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--env", default="pendulum")
    ap.add_argument("--obs", default="trig")
    ap.add_argument("--families", nargs="+", default=list(GRID))
    ap.add_argument("--sizes", nargs="+", type=int, default=None, help="default: the grid")
    ap.add_argument("--set", nargs="*", default=[], help="spec overrides, e.g. num_steps=500")
    ap.add_argument("--splits", type=int, default=24)
    ap.add_argument("--pool-seed", type=int, default=0)
    ap.add_argument("--test-seed", type=int, default=1)
    ap.add_argument("--test-rollouts", type=int, default=5)
    ap.add_argument("--seed", type=int, default=0, help="training seed")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()

    T = 150 if args.env == "ball" else 250
    pool = hp.envs.random_rollouts(args.env, seed=args.pool_seed, num_rollouts=25, num_steps=T,
                                   observation=args.obs)
    test = hp.envs.random_rollouts(args.env, seed=args.test_seed,
                                   num_rollouts=args.test_rollouts, num_steps=250,
                                   observation=args.obs)
    idx = hp.envs.splits(25, 10, args.splits, seed=0)
    data = [(pool.obs[i], pool.act[i]) for i in idx]
    hs = HORIZONS.get(args.env, (1, 5, 10, 15, 20, 25))
    over = dict(kv.split("=", 1) for kv in args.set)
    over = {k: _value(v) for k, v in over.items()}
    print(f"# {args.env} {args.obs}: {args.splits} splits of 10 x {T}, test {args.test_rollouts}"
          f" x 250 (seed {args.test_seed}); {platform.machine()}, {os.cpu_count()} cpus, "
          f"jax {jax.__version__}; overrides {over}")
    cols = "  ".join(f"h={h:<7}" for h in hs)
    print(f"{'family':6} {'size':>4} {'params':>7} {'fit_s':>7} {'compile_s':>9} {'steps':>6}  "
          f"{cols}  load(1m)")
    rows = []
    for fam in args.families:
        for width in args.sizes or GRID[fam]:
            spec = getattr(neural, fam)(width, **over)
            _compile_s[0] = 0.0
            t0 = time.perf_counter()
            fits = spec.fit_many(data, seed=args.seed)
            fit_s, compile_s = time.perf_counter() - t0, _compile_s[0]
            scores = np.array([list(f.nmse(test.obs, test.act, hs).values()) for f in fits])
            steps = np.mean([np.isfinite(f.history).sum() * spec.eval_every for f in fits])
            mean = scores.mean(0)
            load = os.getloadavg()[0]
            print(f"{fam:6} {width:>4} {fits[0].num_params:>7} {fit_s:>7.1f} {compile_s:>9.1f} "
                  f"{steps:>6.0f}  " + "  ".join(f"{v:<9.3g}" for v in mean) + f"  {load:.1f}",
                  flush=True)
            rows.append(dict(family=fam, width=width, params=fits[0].num_params, fit_s=fit_s,
                             compile_s=compile_s, steps=steps, load=load, spec=repr(spec),
                             nmse_mean=dict(zip(hs, mean.tolist(), strict=True)),
                             nmse=scores.tolist()))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(dict(args=vars(args), rows=rows), f, indent=1)


if __name__ == "__main__":
    main()
