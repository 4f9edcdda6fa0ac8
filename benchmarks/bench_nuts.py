"""NUTS mixing on real system-identification data: 4 chains on a pendulum trig subset.

Data: ``--seqs`` uniform-exploration rollouts of ``--steps`` steps of the pendulum observed as
``(cos th, sin th, thdot)`` (``hybrid_ppl.envs.random_rollouts``, as the system-identification
study builds its pool; seed 0). Model: an rAR-HMM with ``--K`` regimes and a recurrent
``--link`` (default: linear in the standardised ``[x, u]``, the rSLDS-style link; ``stationary``
gives the AR-HMM, ``neural`` the study's one-hidden-layer link). EM runs from ``--em-seeds``
seeds (``--restarts`` k-means restarts each); the chains start from the EM fits (``--starts
best``: the fits within 1 nat of the best EM objective, cycled over the chains; ``all``: one
chain per EM seed, whatever optimum it reached), relabelled to the best fit's labelling by
``fit_nuts``.

The metric (``--metric``):

* ``laplace`` (default; ``fit_nuts(metric="laplace")``): a dense inverse mass matrix from the
  Hessian of ``spec.model``'s potential energy in NumPyro's unconstrained space at the best EM
  fit (eigenvalues floored at 1e-8 of the largest), held fixed; only the step size is adapted.
  The pendulum's process noise (variance 1e-4) makes the dynamics weights' posterior sd ~1e-3
  while the prior-dominated sites (initial state, softmax redundancy) have sd ~1-10, and
  NumPyro's windowed mass-matrix estimate adds ``1e-3 * 5 / (n + 5)`` to every variance
  (Stan's regularisation), far above the ~1e-6 variances of the dynamics weights (see
  benchmarks/README.md);
* ``diag`` / ``dense``: NumPyro's own adaptation (``fit_nuts``'s default is ``diag``).

Reports max r-hat and min bulk / tail ESS per site (ArviZ 1.x ``az.rhat``, ``az.ess``),
divergences, tree depths, step sizes and wall times.

    .venv/bin/python benchmarks/bench_nuts.py [--K 2] [--warmup 500] [--draws 500]
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import time
import warnings

import arviz as az
import numpy as np

import hybrid_ppl as hp

DYNAMICS = ("dyn_weights", "dyn_cov")


def pendulum_trig(seqs, steps, seed=0):
    data = hp.envs.random_rollouts("pendulum", seed=seed, num_rollouts=seqs, num_steps=steps,
                                   observation="trig")
    return np.asarray(data.obs), np.asarray(data.act)


def make_spec(K, link, obs_dim, act_dim, init_prior="default"):
    transitions = {"linear": hp.components.Linear, "stationary": hp.Stationary,
                   "neural": hp.components.Neural}[link]()
    kw = {}
    if init_prior == "informative":  # ~20 pseudo-observations of a standard normal x_0
        kw["initial"] = hp.InitialState(gaussian=hp.GaussianRegression(
            weight_precision=1.0, noise_scale=19.0, noise_dof=20.0))
    return hp.RARHMM(K, obs_dim, act_dim, transitions=transitions, **kw)


def relabelled(fit, reference):
    """``fit`` with its regimes matched to ``reference``'s labelling (Hungarian on the dynamics
    weights), so every chain starts in the labelling the Laplace metric was computed in."""
    one = {k: np.asarray(v)[None, None] for k, v in fit.params.items()}
    new, _ = hp.relabel_draws(one, reference)
    return dataclasses.replace(fit, params={k: v[0, 0] for k, v in new.items()})


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--K", type=int, default=2)
    ap.add_argument("--link", choices=("linear", "stationary", "neural"), default="linear")
    ap.add_argument("--seqs", type=int, default=4)
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--chains", type=int, default=4)
    ap.add_argument("--warmup", type=int, default=500)
    ap.add_argument("--draws", type=int, default=500, help="draws per chain")
    ap.add_argument("--metric", choices=("laplace", "diag", "dense"), default="laplace")
    ap.add_argument("--starts", choices=("best", "all"), default="best")
    ap.add_argument("--em-seeds", type=int, default=4)
    ap.add_argument("--restarts", type=int, default=4)
    ap.add_argument("--max-tree-depth", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--init-prior", choices=("default", "informative"), default="default",
                    help="informative: the initial-state Gaussians get ~20 pseudo-observations "
                         "of N(0, I) (the library's: 1 at weight precision 1e-2)")
    ap.add_argument("--target-accept", type=float, default=0.8)
    args = ap.parse_args()
    hp.enable_x64()
    load0 = os.getloadavg()[0]
    obs, act = pendulum_trig(args.seqs, args.steps)
    spec = make_spec(args.K, args.link, obs.shape[-1], act.shape[-1], args.init_prior)

    t0 = time.perf_counter()
    fits = [spec.fit(obs, act, num_iters=200, restarts=args.restarts, seed=s, progress=False)
            for s in range(args.em_seeds)]
    t_em = time.perf_counter() - t0
    objs = np.array([f.objective for f in fits])
    order = np.argsort(-objs)
    if args.starts == "best":
        pool = [fits[i] for i in order if objs[i] > objs.max() - 1.0]
    else:
        pool = [fits[i] for i in order]
    pool = [relabelled(f, pool[0]) for f in pool]
    init = [pool[c % len(pool)] for c in range(args.chains)]

    kwargs = {"max_tree_depth": args.max_tree_depth,
              "target_accept_prob": args.target_accept}
    t0 = time.perf_counter()
    if args.metric == "laplace":
        kwargs["metric"] = "laplace"
        metric = "Laplace at the best EM fit, fixed (fit_nuts(metric='laplace'))"
    else:
        kwargs.update(dense_mass=args.metric == "dense")
        metric = f"NumPyro's windowed {args.metric} adaptation"

    t0 = time.perf_counter()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", hp.SamplerWarning)
        tree = hp.fit_nuts(spec, obs, act, init=init, num_warmup=args.warmup,
                           num_samples=args.draws, seed=args.seed, progress=False, **kwargs)
    t_nuts = time.perf_counter() - t0

    stats = tree["sample_stats"]
    depth = np.asarray(stats["tree_depth"].values)
    step = np.asarray(stats["step_size"].values)[:, -1]
    rhat = az.rhat(tree)
    bulk = az.ess(tree, method="bulk")
    tail = az.ess(tree, method="tail")
    print(f"# pendulum trig, {args.seqs} x {args.steps} steps; rAR-HMM K={args.K}, "
          f"{args.link} link, {args.init_prior} initial-state prior; target accept "
          f"{args.target_accept}; {args.chains} chains x {args.warmup} warm-up + "
          f"{args.draws} draws, "
          f"starts: {args.starts} ({len(pool)} distinct EM fit(s); EM objectives "
          f"{', '.join(f'{o:.1f}' for o in objs)}); metric: {metric}; load average "
          f"{load0:.1f} at start, {os.getloadavg()[0]:.1f} at end")
    print(f"# sampler warnings: {[str(w.message)[:90] for w in caught] or 'none'}")
    print()
    print("| site | entries | max r-hat | min bulk ESS | min tail ESS |")
    print("|---|---|---|---|---|")
    for v in rhat.data_vars:
        mark = "**" if v in DYNAMICS else ""
        print(f"| {mark}{v}{mark} | {int(np.prod(rhat[v].shape))} | {float(rhat[v].max()):.3f} "
              f"| {float(bulk[v].min()):.0f} | {float(tail[v].min()):.0f} |")
    dyn_r = max(float(rhat[v].max()) for v in DYNAMICS)
    dyn_e = min(float(bulk[v].min()) for v in DYNAMICS)
    print()
    print("| dynamics max r-hat | dynamics min bulk ESS | divergences | tree depth median "
          "(max; at max) | step size per chain | relabelled draws | EM s | NUTS s (incl. metric) |")
    print("|---|---|---|---|---|---|---|---|")
    print(f"| {dyn_r:.4f} | {dyn_e:.0f} | {int(np.sum(stats['diverging'].values))} | "
          f"{np.median(depth):.0f} ({depth.max()}; {np.mean(depth >= args.max_tree_depth):.0%}) | "
          f"{', '.join(f'{s:.3g}' for s in step)} | "
          f"{tree.attrs['relabel_permuted_fraction']:.0%} | {t_em:.0f} | {t_nuts:.0f} |")
    print()
    print("tree depths:", dict(zip(*np.unique(depth, return_counts=True), strict=True)))


if __name__ == "__main__":
    main()
