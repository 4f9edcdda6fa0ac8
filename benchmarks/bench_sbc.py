"""Calibration of the NUTS posterior (simulation-based-calibration style, fixed truth).

A small known AR-HMM (K = 2 scalar regimes, sticky switching, well separated fixed points) is
simulated ``--datasets`` times with independent seeds. For each dataset: EM (two seeds x
``--restarts`` k-means restarts) -> ``fit_nuts`` with one chain from each EM fit, relabelled to
the first EM fit's labelling -> that labelling matched to the TRUE regimes by the Hungarian
algorithm on the dynamics weights -> for every scalar dynamics parameter (the 2 x 1 x 2 entries
of ``dyn_weights``: slope and offset, and the 2 diagonal entries of ``dyn_cov``) whether the
central 90 % posterior interval (5 % and 95 % quantiles of the pooled draws) covers the true
value, and the truth's posterior rank (the fraction of draws below it; 0.5 on average when
unbiased, uniform when calibrated).

Why this model: scalar (D = 1) regimes with fixed points 3 and -2, noise sd 0.3 / 0.5 and a 5 %
switching rate are identified without ambiguity from 4 x 100 steps (about 200 steps per regime,
~8 switches per sequence), so the posterior is one well-separated mode (up to labels) that NUTS
mixes over in a few hundred draws: K = 2, D = 1 has 9 free parameters (two initial-state
Gaussians, two transition rows, four AR weights, two noise variances) and the marginal likelihood
is a 100-step scan over 2 states, so one dataset takes seconds. Different slopes *and* noise
levels per regime make the check see a prior that pulls the regimes together.

The priors are the library's defaults (``AutoRegressive()``: weights MN(0, Sigma, 1e6 I), noise
IW(D + 24, 23 * noise_level), with ``noise_level`` the data's pooled AR residual variance;
Dirichlet(2) transition rows). The truth is fixed, not drawn from the prior, so this measures the
frequentist coverage of the Bayesian intervals (near nominal for a weak prior and enough data),
not the rank uniformity of a full SBC.

    .venv/bin/python benchmarks/bench_sbc.py [--datasets 30] [--draws 500] [--warmup 300]
"""

from __future__ import annotations

import argparse
import json
import os
import time
import warnings

import arviz as az
import numpy as np
from scipy.optimize import linear_sum_assignment

import hybrid_ppl as hp
from hybrid_ppl.model import compiled_design

TRUE_PARAMS = {
    "init_probs": np.array([0.5, 0.5]),
    "init_weights": np.array([3.0, -2.0]).reshape(2, 1, 1),
    "init_cov": np.full((2, 1, 1), 0.25),
    "trans_probs": np.array([[0.95, 0.05], [0.05, 0.95]]),
    # x_t = a x_{t-1} + c: fixed points 0.9 / 0.3 = 3 and -1.2 / 0.6 = -2
    "dyn_weights": np.array([[[0.7, 0.9]], [[0.4, -1.2]]]),
    "dyn_cov": np.array([0.3**2, 0.5**2]).reshape(2, 1, 1),
}
GROUPS = ("slope (dyn_weights[..., 0])", "offset (dyn_weights[..., 1])", "noise var (dyn_cov)")


def truth_model():
    return hp.FitResult(spec=hp.ARHMM(2, 1), params=TRUE_PARAMS, history=np.zeros(1))


def fit_spec(noise_dof=None):
    """The spec that is fitted: the library's default priors, or (a diagnostic) the dynamics
    noise prior with ``noise_dof`` instead of 24 (still relative to the data's noise level)."""
    if noise_dof is None:
        return hp.ARHMM(2, 1)
    prior = hp.GaussianRegression(noise_scale=None, noise_dof=noise_dof)
    return hp.ARHMM(2, 1, dynamics=hp.AutoRegressive(prior=prior))


def match_to_truth(em_weights, true_weights):
    """``perm (K,)``: the EM label of each true regime (Hungarian on squared weight distance)."""
    cost = np.sum((true_weights.reshape(len(true_weights), -1)[:, None]
                   - em_weights.reshape(len(em_weights), -1)[None]) ** 2, -1)
    return linear_sum_assignment(cost)[1]


def one_dataset(i, args):
    truth = truth_model()
    spec = fit_spec(args.noise_dof)
    _, obs, _ = truth.sample(1000 + i, args.steps, args.seqs)
    noise_level = float(compiled_design(spec)(spec.batch(obs), None).pooled.noise)
    t0 = time.perf_counter()
    fits = [spec.fit(obs, num_iters=100, restarts=args.restarts, seed=s, progress=False)
            for s in range(args.chains)]
    t_em = time.perf_counter() - t0
    t0 = time.perf_counter()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", hp.SamplerWarning)
        tree = hp.fit_nuts(spec, obs, init=fits, num_warmup=args.warmup,
                           num_samples=args.draws, seed=i, progress=False)
    t_nuts = time.perf_counter() - t0
    post = tree["posterior"]
    W = np.asarray(post["dyn_weights"].values)  # (C, S, K, 1, 2)
    V = np.asarray(post["dyn_cov"].values)[..., 0, 0]  # (C, S, K)
    perm = match_to_truth(np.asarray(fits[0].params["dyn_weights"]),
                          TRUE_PARAMS["dyn_weights"])
    rows = []  # (group, true regime, covered, rank)
    for k in range(2):
        j = perm[k]
        for g, draws, true in ((0, W[:, :, j, 0, 0], TRUE_PARAMS["dyn_weights"][k, 0, 0]),
                               (1, W[:, :, j, 0, 1], TRUE_PARAMS["dyn_weights"][k, 0, 1]),
                               (2, V[:, :, j], TRUE_PARAMS["dyn_cov"][k, 0, 0])):
            lo, hi = np.quantile(draws, [0.05, 0.95])
            rows.append((g, k, bool(lo <= true <= hi), float(np.mean(draws < true))))
    rhat = az.rhat(tree, var_names=["dyn_weights", "dyn_cov"])
    ess = az.ess(tree, var_names=["dyn_weights", "dyn_cov"])
    stats = tree["sample_stats"]
    return {
        "dataset": i, "rows": rows, "perm": perm.tolist(), "noise_level": noise_level,
        "rhat_max": max(float(rhat[v].max()) for v in rhat.data_vars),
        "ess_min": min(float(ess[v].min()) for v in ess.data_vars),
        "divergences": int(np.sum(stats["diverging"].values)),
        "tree_depth_max": int(np.max(stats["tree_depth"].values)),
        "relabel_permuted_fraction": float(tree.attrs["relabel_permuted_fraction"]),
        "em_s": t_em, "nuts_s": t_nuts, "warnings": [str(w.message)[:60] for w in caught],
    }


def binom(hits):
    hits = np.asarray(hits, float)
    p = hits.mean()
    return p, np.sqrt(p * (1 - p) / len(hits))


def table(results, args, load0, load1):
    rows = [(g, k, c, r) for res in results for (g, k, c, r) in res["rows"]]
    dof = "24 (default)" if args.noise_dof is None else f"{args.noise_dof:g}"
    nl = [r["noise_level"] for r in results]
    out = [f"{len(results)} datasets of {args.seqs} x {args.steps} steps, {args.chains} chains x "
           f"{args.warmup} warm-up + {args.draws} draws; noise prior dof {dof}, data noise "
           f"level median {np.median(nl):.3f} (range {min(nl):.3f}-{max(nl):.3f}; true "
           f"variances 0.09, 0.25); load average {load0:.1f} at start, {load1:.1f} at end", "",
           "| parameters | entries | 90 % interval coverage | ± s.e. | mean rank of truth |",
           "|---|---|---|---|---|"]
    for g, name in enumerate(GROUPS):
        for k in range(2):
            sel = [(c, r) for gg, kk, c, r in rows if gg == g and kk == k]
            p, se = binom([c for c, _ in sel])
            out.append(f"| {name}, regime {k} | {len(sel)} | {p:.3f} | {se:.3f} | "
                       f"{np.mean([r for _, r in sel]):.2f} |")
    for g, name in enumerate(GROUPS):
        sel = [(c, r) for gg, _, c, r in rows if gg == g]
        p, se = binom([c for c, _ in sel])
        out.append(f"| **{name}** | {len(sel)} | **{p:.3f}** | {se:.3f} | "
                   f"{np.mean([r for _, r in sel]):.2f} |")
    p, se = binom([c for *_, c, _ in rows])
    out.append(f"| **all** | {len(rows)} | **{p:.3f}** | {se:.3f} | "
               f"{np.mean([r for *_, r in rows]):.2f} |")
    med = lambda key: float(np.median([r[key] for r in results]))  # noqa: E731
    out += ["", "| median r-hat (max over dyn) | worst r-hat | median bulk ESS (min over dyn) | "
            "worst ESS | divergences (total) | datasets with a sampler warning | "
            "max tree depth | median EM s | median NUTS s |",
            "|---|---|---|---|---|---|---|---|---|",
            f"| {med('rhat_max'):.3f} | {max(r['rhat_max'] for r in results):.3f} | "
            f"{med('ess_min'):.0f} | {min(r['ess_min'] for r in results):.0f} | "
            f"{sum(r['divergences'] for r in results)} | "
            f"{sum(bool(r['warnings']) for r in results)} | "
            f"{max(r['tree_depth_max'] for r in results)} | {med('em_s'):.1f} | "
            f"{med('nuts_s'):.1f} |"]
    return "\n".join(out)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--datasets", type=int, default=30)
    ap.add_argument("--draws", type=int, default=500, help="draws per chain after warm-up")
    ap.add_argument("--warmup", type=int, default=300)
    ap.add_argument("--chains", type=int, default=2, help="one EM seed per chain")
    ap.add_argument("--restarts", type=int, default=4, help="k-means restarts per EM fit")
    ap.add_argument("--seqs", type=int, default=4)
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--noise-dof", type=float, default=None,
                    help="diagnostic: the dynamics noise prior's dof (default: the library's 24)")
    ap.add_argument("--json", help="write the per-dataset results here")
    args = ap.parse_args()
    hp.enable_x64()
    load0 = os.getloadavg()[0]
    t0 = time.perf_counter()
    results = []
    for i in range(args.datasets):
        res = one_dataset(i, args)
        results.append(res)
        print(f"dataset {i:2d}: covered {sum(c for *_, c, _ in res['rows'])}/6, r-hat "
              f"{res['rhat_max']:.3f}, ESS {res['ess_min']:.0f}, div {res['divergences']}, "
              f"EM {res['em_s']:.1f} s, NUTS {res['nuts_s']:.1f} s", flush=True)
    print(f"\ntotal {time.perf_counter() - t0:.0f} s\n")
    print(table(results, args, load0, os.getloadavg()[0]))
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"args": vars(args), "results": results}, f, indent=1)


if __name__ == "__main__":
    main()
