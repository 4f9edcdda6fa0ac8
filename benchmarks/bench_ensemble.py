"""Ensembles of EM fits over seeds (``hp.Ensemble``): one start, the best of M by training
objective (the library's restart rule), and the mean forecast of all M.

Two sets of data:

- ``--settings``: the independent draws of bench_draws.py (20 x (10 train, 5 test) rollouts;
  library defaults, ``--shrink`` for the dynamics prior's shrinkage), h = 25 (ball: 100);
- ``--study TASK:K``: the identification study's 24 splits and its one test set, with the
  study's rAR-HMM of K regimes (``sysid.family``: its link and shrinkage), every horizon.

Per draw (or split) the M fits are seeds 0..M-1 (``fit_em_many(seed=m)``: the study's own fit is
seed 0), so "one start" is exactly the study's or bench_draws' fit.

    .venv/bin/python benchmarks/bench_ensemble.py --settings pend-trig-5 pend-trig-9 \
        cart-trig-9 pend-joint-5 ball-2
    .venv/bin/python benchmarks/bench_ensemble.py --study pendulum-trig:9 cartpole-trig:9
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from dataclasses import replace

import numpy as np

import hybrid_ppl as hp
from hybrid_ppl.experiments import figures, sysid

sys.path.insert(0, os.path.dirname(__file__))
from bench_draws import SETTINGS, angles_of, draws, dynamics, parse  # noqa: E402

hp.enable_x64()


def rules(fits, score):
    """{rule: score} for one dataset's M fits; ``score(model) -> value``."""
    best = fits[int(np.argmax([f.objective for f in fits]))]
    return {"one start": score(fits[0]), "best of M by objective": score(best),
            "mean forecast of M": score(hp.Ensemble(fits))}


def run_draws(name, members, shrink, degree=1, link=None, clip=1.0, limits=False,
              angles=False):
    """``degree``: of the regimes' polynomial (2: ``hp.PolynomialAutoRegressive``); ``link``:
    ``(num_steps, weight_scale)`` of the neural link (None: the library's defaults); ``clip``:
    the forecasts' bound (``nmse(..., clip=)``); ``limits``: also the system's state limits
    (``nmse(..., bounds=hp.envs.limits(env, observation))``); ``angles``: the limits' periodic
    columns as ``RARHMM(angles=...)`` (the wrapped angle's increments)."""
    env, observation, K, hidden, T, horizons = SETTINGS[name]
    box = {"clip": clip, "bounds": hp.envs.limits(env, observation) if limits else None}
    H = horizons[-1]
    data = draws(env, observation, T, 20)
    D, U = data[0][0].shape[-1], data[0][1].shape[-1]
    prior = replace(hp.AutoRegressive().prior, shrinkage=shrink)
    dyn = dynamics(prior, degree)
    kw = {} if link is None else {"num_steps": link[0], "weight_scale": link[1]}
    ang = angles_of(env, observation) if angles else ()
    spec = hp.RARHMM(K, D, U, transitions=hp.components.Neural(hidden, **kw), dynamics=dyn,
                     angles=ang)
    fits = [hp.fit_em_many(spec, [(o, a) for o, a, _, _ in data], seed=m, progress=False)
            for m in range(members)]
    rows = [rules([f[i] for f in fits],
                  lambda g, x=x: g.nmse(x[2], x[3], horizons=[H], **box)[H])
            for i, x in enumerate(data)]
    return {r: [row[r] for row in rows] for r in rows[0]}, H


def run_study(task, K, members, model="rarhmm"):
    protocol = sysid.FULL
    t = sysid.TASKS[task]
    pool, test, idx = sysid.task_data(task, protocol)
    obs, act = sysid._arrays(pool, t)
    tobs, tact = sysid._arrays(test, t)
    spec = sysid.family(model, K, task, obs.shape[-1], act.shape[-1], protocol)
    fits = [spec.fit_many([(obs[i], act[i]) for i in idx], seed=protocol.fit_seed + m)
            for m in range(members)]
    rows = [rules([f[i] for f in fits],
                  lambda g: g.nmse(tobs, tact, horizons=t.horizons, clip=t.clip,
                                   bounds=t.bounds()))
            for i in range(len(idx))]
    return {r: {h: [row[r][h] for row in rows] for h in t.horizons} for r in rows[0]}


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--settings", nargs="*", default=[])
    ap.add_argument("--study", nargs="*", default=[], help="TASK:K, e.g. pendulum-trig:9")
    ap.add_argument("--members", type=int, default=4)
    ap.add_argument("--shrink", type=float, default=0.0)
    ap.add_argument("--clip", type=float, default=1.0,
                    help="--settings: the forecasts' bound (training range widened by this "
                    "fraction of its width; 0: the range itself)")
    ap.add_argument("--limits", action="store_true",
                    help="--settings: forecasts also inside the system's state limits")
    ap.add_argument("--angles", action="store_true",
                    help="--settings: the HMMs model the wrapped angle's increments")
    ap.add_argument("--degree", type=int, default=1,
                    help="--settings: regimes polynomial of this degree in [x, u]")
    ap.add_argument("--study-link", action="store_true",
                    help="--settings: the study's neural link (sysid.FULL's steps and scale)")
    ap.add_argument("--model", default="rarhmm", choices=["rarhmm", "quadratic"],
                    help="--study: the study's family whose seeds are ensembled")
    args = parse(ap)
    M = args.members
    print(f"M = {M} members")
    out = {}
    for name in args.settings:
        t0 = time.perf_counter()
        link = (sysid.FULL.link_steps, sysid.FULL.link_scale) if args.study_link else None
        res, H = run_draws(name, M, args.shrink, args.degree, link, args.clip, args.limits,
                           args.angles)
        print(f"\n### {name}, degree {args.degree}, shrinkage {args.shrink:g}, "
              f"link {link or 'default'}, clip {args.clip:g}, limits {args.limits}, "
              f"angles {args.angles}, h = {H}, "
              f"20 draws "
              f"({time.perf_counter() - t0:.0f} s)\n| rule | median | mean | worst (w/m) |\n"
              "|---|---|---|---|")
        for rule, v in res.items():
            v = np.asarray(v)
            print(f"| {rule.replace('M', str(M))} | {np.median(v):.3g} | {v.mean():.3g} | "
                  f"{v.max():.3g} ({v.max() / np.median(v):.1f}x) |")
        out[name] = res
    paper = figures.paper()["nmse"]
    for item in args.study:
        task, K = item.split(":")
        t0 = time.perf_counter()
        res = run_study(task, int(K), M, args.model)
        hs = sysid.TASKS[task].horizons
        ref = paper.get(task, {}).get("rAR-HMM", {})
        print(f"\n### {task}, {sysid.LABELS[args.model]} K = {K} (the study's spec), 24 splits, "
              f"the study's test set ({time.perf_counter() - t0:.0f} s): mean (worst split)\n"
              "| rule | " + " | ".join(f"h={h}" for h in hs) + " |\n|---|"
              + "---|" * len(hs))
        print("| paper's rAR-HMM | " + " | ".join(
            f"{ref[str(h)]:.2g}" if str(h) in ref else "-" for h in hs) + " |")
        for rule, per_h in res.items():
            print(f"| {rule.replace('M', str(M))} | " + " | ".join(
                f"{np.mean(per_h[h]):.2g} ({np.max(per_h[h]):.2g})" for h in hs) + " |")
        out[item] = {r: {str(h): v for h, v in per_h.items()} for r, per_h in res.items()}
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(out, fh, indent=1)


if __name__ == "__main__":
    main()
