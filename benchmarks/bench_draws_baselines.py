"""The study's baselines on the 20 independent draws of bench_draws.py: how far apart the worst
and the median draw are for models that are not the rAR-HMM.

The draws (10 train, 5 test rollouts each) and the h = 25 (ball: 100) mode-rollout NMSE on
each draw's own test set (and the median h = 1 and h = 10) are exactly those of bench_draws.py
and bench_ensemble.py; the families are the identification study's (``sysid.family``: FNN of
the given width, the exact GP; forecasts bounded as there, in the trig spaces by the system's
limits too), fitted on all 20 draws at once (``fit_many``). If the best families of the field
are also far above 3x worst/median, the spread
is the draws' and not the rAR-HMM's.

    .venv/bin/python benchmarks/bench_draws_baselines.py --settings pend-trig-9 cart-trig-9 \
        pend-joint-5 --models fnn:128 fnn:512 gp:0
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

import hybrid_ppl as hp
from hybrid_ppl.experiments import sysid

sys.path.insert(0, os.path.dirname(__file__))
from bench_draws import SETTINGS, draws, parse  # noqa: E402

hp.enable_x64()


def run(name, model, size):
    env, observation, _, _, T, horizons = SETTINGS[name]
    H = horizons[-1]
    data = draws(env, observation, T, 20)
    D, U = data[0][0].shape[-1], data[0][1].shape[-1]
    task = f"{env}-{observation}"
    spec = sysid.family(model, size, task, D, U, sysid.FULL)
    bounds = sysid.TASKS[task].bounds()
    wrapped = {"bounds": bounds} if model in sysid.WRAPPED else {}  # fitted with the box
    t0 = time.perf_counter()
    fits = spec.fit_many([(o, a) for o, a, _, _ in data], seed=0, **wrapped)
    fit_s = time.perf_counter() - t0
    hs = (1, 10, H)  # (draws, 3): h = 1, 10 and the last horizon
    return np.array([[f.nmse(x[2], x[3], horizons=hs, bounds=bounds)[h] for h in hs]
                     for f, x in zip(fits, data, strict=True)]), fit_s


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--settings", nargs="+", default=["pend-trig-9", "cart-trig-9",
                                                      "pend-joint-5"])
    ap.add_argument("--models", nargs="+", default=["fnn:128", "fnn:512", "gp:0"],
                    help="MODEL:SIZE of the study's families, e.g. fnn:128 gp:0 "
                    "gp-wrapped:0")
    args = parse(ap)
    print("| setting (draws' data) | model | h=1 median | h=10 median | h=25 median | mean | "
          "worst (w/m) | fit s |\n|---|---|---|---|---|---|---|---|")
    out = {}
    for name in args.settings:
        for item in args.models:
            model, size = item.split(":")
            r, fit_s = run(name, model, int(size))
            v = r[:, -1]
            print(f"| {name} | {item} | {np.median(r[:, 0]):.2g} | {np.median(r[:, 1]):.2g} | "
                  f"{np.median(v):.3g} | {v.mean():.3g} | {v.max():.3g} "
                  f"({v.max() / np.median(v):.1f}x) | {fit_s:.0f} |", flush=True)
            out[f"{name}/{item}"] = v.tolist()
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f)


if __name__ == "__main__":
    main()
