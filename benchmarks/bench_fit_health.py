"""Are the bad draws collapsed fits? What the training data say about each of the 20 fits.

On the independent draws of bench_draws.py (library defaults, one start), per fit: the h = 25
mode-rollout NMSE on its own test set, and what a user can see without a test set -- the
smallest expected occupancy of a regime on the training data (smoothed steps), the largest
spectral radius of a regime's state matrix ``A`` among regimes holding more than 20 steps, the
smallest eigenvalue of any regime's noise covariance -- and, with the test set, its held-out
log-likelihood per step and the smallest regime occupancy on it. Prints the fits sorted by
NMSE and each quantity's Spearman rank correlation with it.

    .venv/bin/python benchmarks/bench_fit_health.py --setting pend-trig-9
"""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np
from scipy.stats import spearmanr

import hybrid_ppl as hp

sys.path.insert(0, os.path.dirname(__file__))
from bench_draws import SETTINGS, draws, parse  # noqa: E402

hp.enable_x64()

COLUMNS = ("min occupancy (train)", "max spectral radius", "log10 min noise eigenvalue",
           "held-out log-lik / step", "min occupancy (test)")


def health(fit, obs, act, tobs, tact):
    """The row of :data:`COLUMNS` for one fit."""
    occ = np.asarray(fit.smoother(obs, act).smoothed).sum((0, 1))  # (K,)
    m = fit.dynamics_matrices()
    rho = np.array([np.abs(np.linalg.eigvals(A[0])).max() for A in m["A"]])
    eig = min(np.linalg.eigvalsh(c).min() for c in m["cov"])
    ll = float(np.sum(fit.log_likelihood(tobs, tact))) / tobs.shape[0] / tobs.shape[1]
    tocc = np.asarray(fit.smoother(tobs, tact).smoothed).sum((0, 1))
    return occ.min(), rho[occ > 20].max(), np.log10(eig), ll, tocc.min()


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--setting", default="pend-trig-9", choices=list(SETTINGS))
    args = parse(ap)
    env, observation, K, hidden, T, horizons = SETTINGS[args.setting]
    H = horizons[-1]
    data = draws(env, observation, T, 20)
    D, U = data[0][0].shape[-1], data[0][1].shape[-1]
    spec = hp.RARHMM(K, D, U, transitions=hp.components.Neural(hidden),
                     dynamics=hp.AutoRegressive(lags=1))
    fits = hp.fit_em_many(spec, [(o, a) for o, a, _, _ in data], num_iters=100, seed=0,
                          progress=False)
    rows = np.array([(f.nmse(to, ta, horizons=[H])[H], *health(f, o, a, to, ta))
                     for f, (o, a, to, ta) in zip(fits, data, strict=True)])
    print(f"\n{args.setting}, library defaults, one start, 20 draws\n"
          f"| h={H} NMSE | " + " | ".join(COLUMNS) + " |\n" + "|---" * (len(COLUMNS) + 1) + "|")
    for row in rows[np.argsort(rows[:, 0])]:
        print("| " + " | ".join(f"{v:.3g}" for v in row) + " |")
    print("\nSpearman rank correlation with the NMSE: " + ", ".join(
        f"{c} {spearmanr(rows[:, 0], rows[:, j])[0]:.2f}" for j, c in enumerate(COLUMNS, 1)))


if __name__ == "__main__":
    main()
