"""Which regime class forecasts best on the 20 independent draws of bench_draws.py?

Each configuration ``K:degree:shrinkage[:weight_precision]`` is the rAR-HMM with K regimes whose
dynamics are polynomial of ``degree`` in ``[x_{t-1}, u_{t-1}]`` (1: linear), the dynamics prior's
shrinkage to the pooled fit and its ridge strength (default 1e-6, the library's), the study's
neural link (100 Adam steps per M-step, weight prior std 10), 100 EM iterations, one start.
``rff:K:M:c:shrinkage:weight_precision``: regimes linear in ``v = [x_{t-1}, u_{t-1}]`` plus M
random Fourier features ``sqrt(2/M) cos(v Omega + b)`` of an RBF kernel whose length scales are c
times each input's standard deviation over the draws (a prototype, :class:`FourierAutoRegressive`
below: the regression stays linear in the weights, so EM's M-step stays closed-form).
Forecasts are bounded as in the study's trig tasks (training range widened by its width, and
the system's limits). Prints the median h = 1 and h = 10 NMSE and the median / mean / worst
h = 25 NMSE over the draws, each scored on its own 5 test rollouts.

    .venv/bin/python benchmarks/bench_regime_class.py --system cartpole --observation trig \
        --configs 1:2:0 5:2:50 1:3:0 5:3:50 5:2:50:10 rff:1:500:5:0:1e-2
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from dataclasses import dataclass, replace

import jax
import jax.numpy as jnp
import numpy as np

import hybrid_ppl as hp

sys.path.insert(0, os.path.dirname(__file__))
from bench_draws import draws, dynamics, parse  # noqa: E402

hp.enable_x64()


@dataclass(frozen=True)
class FourierAutoRegressive(hp.AutoRegressive):
    """Prototype: features ``[v, sqrt(2/M) cos(v Omega + b), 1]`` of ``v = [x_{t-1}, ..., u]``,
    ``Omega (P, M) ~ N(0, diag(scales)^-2)``, ``b ~ U[0, 2 pi)`` drawn from ``seed``."""

    num_rff: int = 500
    scales: tuple = ()
    seed: int = 0

    def num_features(self, obs_dim: int, act_dim: int) -> int:
        return self.lags * obs_dim + act_dim + self.num_rff + int(self.affine)

    def features(self, history, u):
        v = jnp.concatenate([history.reshape(history.shape[:-2] + (-1,)), u], -1)
        k1, k2 = jax.random.split(jax.random.key(self.seed))
        omega = jax.random.normal(k1, (v.shape[-1], self.num_rff)) / jnp.asarray(
            self.scales)[:, None]
        b = jax.random.uniform(k2, (self.num_rff,), maxval=2 * jnp.pi)
        parts = [v, jnp.sqrt(2.0 / self.num_rff) * jnp.cos(v @ omega + b)]
        if self.affine:
            parts.append(jnp.ones(u.shape[:-1] + (1,)))
        return jnp.concatenate(parts, -1)


def spec_of(config: str, D: int, U: int, std) -> hp.RARHMM:
    """``std (D + U,)``: the inputs' standard deviations (the random features' length scales)."""
    if config.startswith("rff:"):
        K, M, c, shrink, wp = config.split(":")[1:]
        prior = replace(hp.AutoRegressive().prior, shrinkage=float(shrink),
                        weight_precision=float(wp))
        dyn = FourierAutoRegressive(lags=1, prior=prior, num_rff=int(M),
                                    scales=tuple(float(c) * float(s) for s in std))
    else:
        K, degree, shrink, *wp = config.split(":")
        prior = replace(hp.AutoRegressive().prior, shrinkage=float(shrink),
                        weight_precision=float(wp[0]) if wp else 1e-6)
        dyn = dynamics(prior, int(degree))
    link = hp.components.Neural((24,), num_steps=100, weight_scale=10.0)
    return hp.RARHMM(int(K), D, U, transitions=link, dynamics=dyn)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--system", default="cartpole", choices=["pendulum", "cartpole"])
    ap.add_argument("--observation", default="trig", choices=["trig", "joint"])
    ap.add_argument("--configs", nargs="+", default=["1:2:0", "5:2:50"])
    ap.add_argument("--mode", default="mode", choices=["mode", "mean"])
    args = parse(ap)
    data = draws(args.system, args.observation, 250, 20)
    box = {"clip": 1.0, "bounds": hp.envs.limits(args.system, args.observation)}
    D, U = data[0][0].shape[-1], data[0][1].shape[-1]
    std = np.concatenate([np.concatenate([o, a], -1).reshape(-1, D + U)
                          for o, a, _, _ in data]).std(0)
    hs = (1, 10, 25)
    print(f"\n{args.system} {args.observation}, 20 draws, {args.mode} rollout\n"
          "| configuration | h=1 median | h=10 median | h=25 median | mean | "
          "worst | s |\n|---|---|---|---|---|---|---|")
    for config in args.configs:
        t0 = time.perf_counter()
        fits = hp.fit_em_many(spec_of(config, D, U, std), [(o, a) for o, a, _, _ in data],
                              num_iters=100, seed=0, progress=False)
        r = np.array([[f.nmse(te_o, te_a, horizons=hs, mode=args.mode, **box)[h] for h in hs]
                      for f, (_, _, te_o, te_a) in zip(fits, data, strict=True)])
        med = np.median(r, 0)
        print(f"| {config} | {med[0]:.2g} | {med[1]:.2g} | {med[2]:.3g} | {r[:, 2].mean():.3g} "
              f"| {r[:, 2].max():.3g} | {time.perf_counter() - t0:.0f} |", flush=True)


if __name__ == "__main__":
    main()
