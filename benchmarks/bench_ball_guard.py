"""Can the ball's training data tell where the bounce happens? Its guard, fit by fit.

The ball's dynamics are two exact affine maps (flight; bounce: ``h = 0, hdot = -0.8 hdot``),
and a step bounces iff the flight step would end below the ground, ``h + dt hdot <= g dt^2/2``
(for ``h >= 0``): a line in the state. Both maps are identified to machine precision by every
fit of the study; its whole error is the link's choice of regime at test steps near that line.
The training data only bound the line: the bounce steps' and the flight steps' states leave a
band between them. Per split of the study (its pool, splits and fit settings), this prints how
many test transitions are put in the wrong regime by

- the study's fit (the rAR-HMM, K = 2, its neural link; one-step mode forecasts off by > 1e-6),
- the same rAR-HMM with a linear link (``hybrid_ppl.components.Linear``; it can draw the line
  exactly, and a sharp one needs large weights: a flat weight prior, 500 full-batch Adam steps
  of 0.1),
- the same rAR-HMM with the neural link plus a linear term (``SkipNeural`` of bench_draws.py,
  a prototype),
- the maximum-margin line through the split's training labels (the best any linear guard the
  data alone pin down can do; a linear program),
- the true line with the split's intercept band's midpoint (the slope known, the offset learnt),

on the study's 250-step test rollouts and their first 150 steps (the training rollouts' length),
and the fit's h = 100 NMSE on both.

    .venv/bin/python benchmarks/bench_ball_guard.py
"""

from __future__ import annotations

import os
import platform
import sys
import time
from dataclasses import replace

import numpy as np
from scipy.optimize import linprog

import hybrid_ppl as hp
from hybrid_ppl.components import Linear
from hybrid_ppl.experiments import sysid

sys.path.insert(0, os.path.dirname(__file__))
from bench_draws import SkipNeural  # noqa: E402

hp.enable_x64()


def bounces(obs):
    """(N, T-1) bool: the step t -> t+1 bounced (the speed jumps up; flight only lowers it)."""
    return obs[:, 1:, 1] > obs[:, :-1, 1]


def max_margin(obs):
    """``(a, c)`` of the line ``h + a hdot = c`` separating the bounce steps' states (below)
    from the flight steps' (above) with the largest margin in h."""
    y = bounces(obs).ravel()
    X = obs[:, :-1].reshape(-1, 2)
    s = np.where(y, 1.0, -1.0)
    # maximise m: s (h + a hdot - c) <= -m for every step
    A = np.stack([s * X[:, 1], -s, np.ones(len(s))], 1)
    r = linprog([0, 0, -1], A_ub=A, b_ub=-s * X[:, 0], bounds=[(None, None)] * 2 + [(0, None)])
    return r.x[0], r.x[1]


def wrong(obs, a, c, n):
    """Transitions among the first ``n`` steps that the guard ``h + a hdot <= c`` misplaces."""
    pred = obs[:, :-1, 0] + a * obs[:, :-1, 1] <= c
    return int((pred != bounces(obs))[:, :n - 1].sum())


def main():
    task, P = "ball", sysid.FULL
    t = sysid.TASKS[task]
    params = hp.envs.get_system("ball").Params()
    dt, g = params.dt, params.g
    pool, test, idx = sysid.task_data(task, P)
    obs, act = sysid._arrays(pool, t)
    tobs, tact = sysid._arrays(test, t)
    T = tobs.shape[1]
    study = sysid.family("rarhmm", 2, task, 2, 0, P)
    linear = replace(study, spec=replace(study.spec, transitions=Linear(
        num_steps=500, weight_scale=1e3, learning_rate=0.1, batch_size=None)))
    data = [(obs[i], act[i]) for i in idx]
    t0 = time.perf_counter()
    fits = study.fit_many(data, seed=P.fit_seed)
    fit_s = time.perf_counter() - t0
    lin = linear.fit_many(data, seed=P.fit_seed)
    skip = replace(study, spec=replace(study.spec, transitions=SkipNeural(
        hidden=study.spec.transitions.hidden, num_steps=P.link_steps, weight_scale=P.link_scale)))
    skips = skip.fit_many(data, seed=P.fit_seed)

    def score(f):  # ((wrong regimes on 150, T steps), (h = 100 NMSE on 150, T steps))
        fc = np.asarray(f.forecast(tobs, tact, horizon=1, clip=t.clip))[:, :-1, 0]
        off = np.abs(fc - tobs[:, 1:]).max(-1) > 1e-6  # (N, T-1)
        nm = tuple(f.nmse(tobs[:, :n], tact[:, :n], horizons=(100,), clip=t.clip)[100]
                   for n in (150, T))
        return (int(off[:, :149].sum()), int(off.sum())), nm

    rows = []  # per split: {guard: (wrong on 150, T steps)}, {model: NMSE}, slope, band
    for s, (f, fl, fs) in enumerate(zip(fits, lin, skips, strict=True)):
        o = obs[idx[s]]
        v, y = o[:, :-1, 0] + dt * o[:, :-1, 1], bounces(o)
        lo, hi = v[y].max(), v[~y].min()  # the true slope's band of offsets
        a, c = max_margin(o)
        (wf, nf), (wl, nl), (ws, ns) = score(f), score(fl), score(fs)
        misplaced = {"the fit": wf,
                     "the max-margin line": tuple(wrong(tobs, a, c, n) for n in (150, T)),
                     "the true slope": tuple(wrong(tobs, dt, (lo + hi) / 2, n)
                                             for n in (150, T)),
                     "the linear link": wl, "the neural + linear link": ws}
        rows.append((misplaced, {"the fit": nf, "the linear link": nl,
                                 "the neural + linear link": ns}, a, (lo, hi)))
    print(f"ball, K = 2, the study's rAR-HMM on {len(idx)} splits ({fit_s:.0f} s), "
          f"{platform.processor() or platform.machine()}; true guard h + {dt} hdot <= "
          f"{g * dt ** 2 / 2:.5f}; test: {tobs.shape[0]} x {T} steps, "
          f"{int(bounces(tobs).sum())} bounces ({int(bounces(tobs)[:, :149].sum())} in the "
          "first 150 steps)\n")
    print("| split | fit: wrong regime (150 / 250 steps) | fit h=100 NMSE (150 / 250) "
          "| max-margin line: wrong (150 / 250), slope | true slope: offset band, wrong "
          "(150 / 250) | linear link: wrong (150 / 250), h=100 NMSE (150 / 250) |")
    print("|---|---|---|---|---|---|")
    for s, (w, nm, a, (lo, hi)) in enumerate(rows):
        print(f"| {s} | {w['the fit'][0]} / {w['the fit'][1]} | {nm['the fit'][0]:.2g} / "
              f"{nm['the fit'][1]:.2g} | {w['the max-margin line'][0]} / "
              f"{w['the max-margin line'][1]}, {a:.4f} | [{lo:.4f}, {hi:.4f}], "
              f"{w['the true slope'][0]} / {w['the true slope'][1]} | "
              f"{w['the linear link'][0]} / {w['the linear link'][1]}, "
              f"{nm['the linear link'][0]:.2g} / {nm['the linear link'][1]:.2g} |")
    exact = {g: tuple(sum(r[0][g][i] == 0 for r in rows) for i in (0, 1)) for g in rows[0][0]}
    mean = {m: tuple(np.mean([r[1][m][i] for r in rows]) for i in (0, 1)) for m in rows[0][1]}
    print("\nsplits with no wrong regime, 150 / 250 steps: " + ", ".join(
        f"{g} {z[0]} / {z[1]}" for g, z in exact.items()) + f" (of {len(rows)}); h = 100 mean "
          "NMSE 150 / 250 steps: " + ", ".join(f"{m} {v[0]:.3g} / {v[1]:.3g}"
                                              for m, v in mean.items()))

if __name__ == "__main__":
    main()
