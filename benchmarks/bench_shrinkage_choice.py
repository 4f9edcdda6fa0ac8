"""Can the data choose the shrinkage? Two rules, on the draws of bench_draws.py.

``GaussianRegression(shrinkage=kappa)`` cuts the worst draw on the trig tasks and ruins the
ball's bounce regime (benchmarks/README.md). This script asks whether the training data alone
can tell the two cases apart, by two rules:

- **cross-validated forecast error**: fit each draw's training rollouts 0-4 and score the
  mode-rollout NMSE at the last horizon on 5-9, and the other way round; per draw, compare
  kappa = 0 and kappa = ``--kappa`` by that error (``--threshold T``: keep the shrinkage unless
  its error is more than T times the unshrunk one), and report the full-data fit of the chosen
  kappa on the draw's own test set, against both fixed choices;
- **the evidence (type-II likelihood) per regime**: after the kappa = 0 fit, the marginal
  likelihood of each regime's responsibility-weighted data, the weights integrated out under
  ``MN(M0, Sigma_k, (1e-6 I + kappa G)^-1)`` with ``Sigma_k`` at its fitted value, on a grid of
  kappa; reported is the kappa >= 1 it prefers and its gain from kappa = 1 to ``--kappa``.

    .venv/bin/python benchmarks/bench_shrinkage_choice.py --settings pend-trig-5 ball-2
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

sys.path.insert(0, os.path.dirname(__file__))
from bench_draws import SETTINGS, draws, parse  # noqa: E402

hp.enable_x64()
GRID = np.array([1.0, 3.0, 10.0, 30.0, 50.0, 100.0, 300.0, 1000.0])


def log_evidence(fit, obs, act):
    """(K, len(GRID)) log marginal likelihood of each regime's weighted data (see above)."""
    d = fit._design(obs, act)
    r = np.asarray(fit.smoother(obs, act).smoothed) * np.asarray(d.dyn_mask)[..., None]
    F, D = d.dyn_X.shape[-1], d.obs.shape[-1]
    x, y = np.asarray(d.dyn_X).reshape(-1, F), np.asarray(d.obs).reshape(-1, D)
    e = y - x @ np.asarray(d.pooled.weights).T  # residuals of the pooled fit M0
    G, cov = np.asarray(d.pooled.gram), np.asarray(fit.params["dyn_cov"])
    out = np.zeros((r.shape[-1], len(GRID)))
    for k in range(r.shape[-1]):
        w = r[..., k].reshape(-1, 1)
        Sxx, E, R0 = (x * w).T @ x, (e * w).T @ x, (e * w).T @ e
        for j, kappa in enumerate(GRID):
            P = 1e-6 * np.eye(F) + kappa * G
            A = P + Sxx
            quad = np.trace(np.linalg.solve(cov[k], R0 - E @ np.linalg.solve(A, E.T)))
            out[k, j] = -0.5 * D * (np.linalg.slogdet(A)[1] - np.linalg.slogdet(P)[1]) - 0.5 * quad
    return out, r.reshape(-1, r.shape[-1]).sum(0)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--settings", nargs="+", default=list(SETTINGS))
    ap.add_argument("--draws", type=int, default=20)
    ap.add_argument("--kappa", type=float, default=50.0)
    ap.add_argument("--threshold", type=float, nargs="+", default=[1.0, 3.0])
    args = parse(ap)
    results = {}
    for name in args.settings:
        t0 = time.perf_counter()
        env, observation, K, hidden, T, horizons = SETTINGS[name]
        H = horizons[-1]
        data = draws(env, observation, T, args.draws)
        D, U = data[0][0].shape[-1], data[0][1].shape[-1]
        res = {}
        for kappa in (0.0, args.kappa):
            prior = replace(hp.AutoRegressive().prior, shrinkage=kappa)
            spec = hp.RARHMM(K, D, U, transitions=hp.components.Neural(hidden),
                             dynamics=hp.AutoRegressive(lags=1, prior=prior))
            halves = [hp.fit_em_many(spec, [(o[s], a[s]) for o, a, _, _ in data], progress=False)
                      for s in (slice(0, 5), slice(5, 10))]
            cv = [0.5 * (fa.nmse(o[5:], a[5:], horizons=[H])[H]
                         + fb.nmse(o[:5], a[:5], horizons=[H])[H])
                  for fa, fb, (o, a, _, _) in zip(*halves, data, strict=True)]
            full = hp.fit_em_many(spec, [(o, a) for o, a, _, _ in data], progress=False)
            res[kappa] = {
                "cv": np.asarray(cv, float),
                "test": np.array([f.nmse(to, ta, horizons=[H])[H]
                                  for f, (_, _, to, ta) in zip(full, data, strict=True)]),
                "fits": full}
        cv0, cvk = res[0.0]["cv"], res[args.kappa]["cv"]
        t0s, tks = res[0.0]["test"], res[args.kappa]["test"]
        print(f"\n### {name} (h = {H}, kappa {args.kappa:g} vs 0, {args.draws} draws, "
              f"{time.perf_counter() - t0:.0f} s)\n"
              f"corr(log CV ratio, log test ratio) = "
              f"{np.corrcoef(np.log(cvk / cv0), np.log(tks / t0s))[0, 1]:.2f}\n"
              "| rule | shrunk draws | median | mean | worst (w/m) |\n|---|---|---|---|---|")
        rows = {"kappa = 0": (np.zeros(args.draws, bool), t0s),
                f"kappa = {args.kappa:g}": (np.ones(args.draws, bool), tks)}
        for thr in args.threshold:
            pick = cvk <= thr * cv0
            rows[f"CV, threshold {thr:g}"] = (pick, np.where(pick, tks, t0s))
        for label, (pick, v) in rows.items():
            print(f"| {label} | {pick.sum()} | {np.median(v):.3g} | {v.mean():.3g} | "
                  f"{v.max():.3g} ({v.max() / np.median(v):.1f}x) |")
        ev_pref, ev_gain, sizes = [], [], []
        j = int(np.argmin(np.abs(GRID - args.kappa)))
        for f, (o, a, _, _) in zip(res[0.0]["fits"], data, strict=True):
            ev, n = log_evidence(f, o, a)
            ev_pref.append(GRID[np.argmax(ev, 1)])
            ev_gain.append(ev[:, j] - ev[:, 0])
            sizes.append(n)
        ev_pref, ev_gain, sizes = map(np.array, (ev_pref, ev_gain, sizes))
        print(f"evidence, every regime of every draw ({ev_pref.size}): preferred kappa "
              f"median {np.median(ev_pref):g} (share preferring >= {args.kappa:g}: "
              f"{np.mean(ev_pref >= args.kappa):.2f}); log-evidence gain kappa 1 -> "
              f"{GRID[j]:g} median {np.median(ev_gain):.3g}, range {ev_gain.min():.3g} to "
              f"{ev_gain.max():.3g}; regime sizes {sizes.min():.0f}-{sizes.max():.0f} steps")
        results[name] = {"kappa": args.kappa, "cv0": cv0.tolist(), "cvk": cvk.tolist(),
                         "test0": t0s.tolist(), "testk": tks.tolist(),
                         "evidence_preferred": ev_pref.tolist(),
                         "evidence_gain": ev_gain.tolist(), "regime_sizes": sizes.tolist()}
        if args.json:
            with open(args.json, "w") as fh:
                json.dump(results, fh, indent=1)


if __name__ == "__main__":
    main()
