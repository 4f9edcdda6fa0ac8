"""Bounding forecasts: the training range widened (the default), the range itself, or the
system's own state limits.

Every forecast state is clipped to a box. The library's default box is each fit's training range
widened by ``clip`` times its width on each side (``clip=1.0``); ``clip=0`` is the range itself.
The third box is the system's known state limits, ``bounds=hp.envs.limits(env, "trig")``
(``cos``, ``sin`` in [-1, 1], the pendulum's speed clip ±8 rad/s, the cart-pole's ±5 m, ±5 m/s
and ±10 rad/s), on top of the default box (which contains it here). The velocities saturate at
those limits, and a rollout that misses a saturation by a little runs past it for the rest of the
horizon; a training range that misses a limit instead cuts legitimate test states. Quadratic
regimes with the study's link and shrinkage, one start.

    .venv/bin/python benchmarks/bench_bounds.py --study pendulum-trig:9 cartpole-trig:9 \\
        --draws pend-trig-9 cart-trig-9

``--study TASK:K``: the study's 24 splits and test set (``sysid`` family ``--family``);
``--draws NAME``: the 20 independent draws of ``bench_draws.py``. In the joint spaces the box is
the angle's wrap ``[-pi, pi)`` and the velocity clips. ``--angles``: the HMMs model the wrapped
angle's increments (``RARHMM(angles=...)``, the limits' periodic columns).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys

import numpy as np

import hybrid_ppl as hp
from hybrid_ppl.experiments import sysid

sys.path.insert(0, os.path.dirname(__file__))
from bench_draws import SETTINGS, angles_of, draws, parse  # noqa: E402

hp.enable_x64()
HORIZONS = [1, 5, 10, 15, 20, 25]


def report(name, fits, tests, env, observation):
    print(f"\n### {name}\n| box | " + " | ".join(f"h={h} mean" for h in HORIZONS)
          + " | h=25 median / worst (w/m) |\n|---|" + "---|" * (len(HORIZONS) + 1))
    limits = hp.envs.limits(env, observation)
    for label, kw in (("training range widened (clip 1.0)", {}),
                      ("training range (clip 0)", {"clip": 0.0}),
                      ("system limits", {"bounds": limits})):
        v = np.array([[f.nmse(o, a, horizons=HORIZONS, **kw)[h] for h in HORIZONS]
                      for f, (o, a) in zip(fits, tests, strict=True)])
        last = v[:, -1]
        print(f"| {label} | " + " | ".join(f"{m:.2g}" for m in v.mean(0))
              + f" | {np.median(last):.2g} / {last.max():.2g} "
              f"({last.max() / np.median(last):.1f}x) |", flush=True)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--study", nargs="*", default=[], help="TASK:K, e.g. pendulum-trig:9")
    ap.add_argument("--draws", nargs="*", default=[], help="bench_draws settings")
    ap.add_argument("--family", default="quadratic", choices=["quadratic", "rarhmm"],
                    help="regimes quadratic (default) or linear in [x, u]; the shrinkage is the "
                         "study's for the space (50 trig, 0 joint)")
    ap.add_argument("--angles", action="store_true",
                    help="the periodic columns of the limits as RARHMM(angles=...)")
    args = parse(ap)
    for item in args.study:
        task, K = item.split(":")
        t = sysid.TASKS[task]
        pool, test, idx = sysid.task_data(task, sysid.FULL)
        family = args.family + "-wrapped" * args.angles
        spec = sysid.family(family, int(K), task, pool.obs.shape[-1], pool.act.shape[-1],
                            sysid.FULL)
        fits = spec.fit_many([(pool.obs[i], pool.act[i]) for i in idx], seed=sysid.FULL.fit_seed)
        report(f"study {task}, {args.family} K={K}, 24 splits", fits,
               [(test.obs, test.act)] * len(fits), t.env, t.observation)
    for name in args.draws:
        env, observation, K, hidden, T, _ = SETTINGS[name]
        data = draws(env, observation, T, 20)
        D, U = data[0][0].shape[-1], data[0][1].shape[-1]
        shrinkage = 50.0 if observation == "trig" else 0.0
        prior = dataclasses.replace(hp.AutoRegressive().prior, shrinkage=shrinkage)
        link = hp.components.Neural(hidden, num_steps=sysid.FULL.link_steps,
                                    weight_scale=sysid.FULL.link_scale)
        angles = angles_of(env, observation) if args.angles else ()
        spec = hp.RARHMM(K, D, U, transitions=link, angles=angles,
                         dynamics=hp.PolynomialAutoRegressive(
                             lags=1, prior=prior, degree=2 if args.family == "quadratic" else 1))
        fits = hp.fit_em_many(spec, [(o, a) for o, a, _, _ in data], progress=False)
        report(f"draws {name}, {args.family}, angles {angles}, 20 draws", fits,
               [(x[2], x[3]) for x in data], env, observation)


if __name__ == "__main__":
    main()
