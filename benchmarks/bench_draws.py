"""Robustness over independent data draws (system-identification protocol).

For each setting (system, observation, K), draw ``--draws`` independent (train, test) pairs
(train: 10 rollouts x 250 steps of uniform exploration, seed ``1000 + i``; test: 5 x 250, seed
``50000 + i``), fit all train sets as ONE compiled program (``hp.fit_em_many``), and report the
median / mean / worst and worst/median of the h = 10 and h = 25 mode-rollout NMSE and of the
held-out log-likelihood per step.

    PYTHONPATH=/tmp/base/src .venv/bin/python benchmarks/bench_draws.py --settings pend-trig-5
    .venv/bin/python benchmarks/bench_draws.py --settings all --restarts 1 4 --json out.json

Configuration (default: the library's defaults on the PYTHONPATH):
    --noise-scale / --noise-dof / --weight-precision  override the AR noise prior;
    --rel-noise C --rel-dof N  data-relative prior: psi = C * N * s2, noise_dof = N + 1, where s2
        is the mean per-coordinate residual variance of ONE pooled linear AR fit of the draws
        (a prototype: the spec is shared by the draws of one setting, so s2 is pooled over them);
    restarts are run as separate seeds (``fit_em_many(..., restarts=1, seed=r)``) and the best by
        final training objective is selected here (the library's rule), so every restart's
        held-out numbers are kept in the JSON;
    --heldback N: also the held-back rule: the restarts are fitted on the first 8 training
        sequences, the one with the best log-likelihood of the 2 held back is continued for N EM
        iterations on all 10.
    --init-min-frac / --init-floor / --init-feats: prototype initialisations (kmeans_minsize);
    --link-steps / --link-scale / --link-lr / --link-batch: the link's Adam steps per M-step,
        weight prior std, step size and mini-batch (0: full); --link linear: a linear link; --link
        skip: the neural link plus a linear term (the prototype SkipNeural);
    --clip: the forecasts' bound (``fit.nmse(..., clip=)``); --limits: also the system's state
        limits (``fit.nmse(..., bounds=hp.envs.limits(env, observation))``); --angles: the
        limits' periodic columns as ``RARHMM(angles=...)``; --ridge: the ridge's units.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from dataclasses import dataclass, replace

import jax
import jax.numpy as jnp
import numpy as np
import numpyro
import numpyro.distributions as dist

import hybrid_ppl as hp

hp.enable_x64()

HORIZONS = [1, 5, 10, 15, 20, 25]
SETTINGS = {  # name: (env, observation, K, hidden, num_steps, horizons)
    "pend-trig-5": ("pendulum", "trig", 5, (24,), 250, HORIZONS),
    "pend-trig-9": ("pendulum", "trig", 9, (24,), 250, HORIZONS),
    "pend-joint-5": ("pendulum", "joint", 5, (24,), 250, HORIZONS),
    "pend-joint-9": ("pendulum", "joint", 9, (24,), 250, HORIZONS),
    "cart-trig-5": ("cartpole", "trig", 5, (24,), 250, HORIZONS),
    "cart-trig-9": ("cartpole", "trig", 9, (24,), 250, HORIZONS),
    "ball-2": ("ball", "joint", 2, (16,), 150, [1, 10, 25, 50, 75, 100]),
    "cart-joint-3": ("cartpole", "joint", 3, (24,), 250, HORIZONS),
    "cart-joint-9": ("cartpole", "joint", 9, (24,), 250, HORIZONS),
    # one regime: a single global map (with --degree 2, quadratic in [x, u])
    "pend-joint-1": ("pendulum", "joint", 1, (24,), 250, HORIZONS),
    "cart-joint-1": ("cartpole", "joint", 1, (24,), 250, HORIZONS),
}


def angles_of(env, observation) -> tuple[int, ...]:
    """The periodic columns of the system's limits (its wrapped angles), as ``RARHMM(angles=)``."""
    return hp.envs.limits(env, observation).angles


def dynamics(prior, degree: int = 1):
    """The benchmarks' regime dynamics: linear (``degree`` 1) or polynomial in
    ``[x_{t-1}, u_{t-1}]``, one lag, under ``prior``."""
    return (hp.AutoRegressive(lags=1, prior=prior) if degree == 1 else
            hp.PolynomialAutoRegressive(lags=1, prior=prior, degree=degree))


@dataclass(frozen=True)
class SkipNeural(hp.Recurrent):
    """Prototype link (``--link skip``): the neural link plus a linear term, ``g(v) = MLP(v) +
    W v``, ``W (K, P) ~ Normal(0, skip_scale)``: linear where the data are sparse (a guard's
    far side), bent where they are not. Subclassed through the components' contract: the
    gradient M-step climbs the extra site's prior as it climbs the network's."""

    skip_scale: float = 100.0

    def sample(self, num_states: int, in_dim: int) -> dict:
        out = super().sample(num_states, in_dim)
        out["trans_skip"] = numpyro.sample("trans_skip", dist.Normal(0.0, self.skip_scale)
                                           .expand([num_states, in_dim]).to_event(2))
        return out

    def init(self, key, num_states: int, in_dim: int) -> dict:
        return super().init(key, num_states, in_dim) | {
            "trans_skip": jnp.zeros((num_states, in_dim))}

    def _g_flat(self, params, v):
        return super()._g_flat(params, v) + v @ params["trans_skip"].T


def kmeans_minsize(spec, d, key, num_iters=25, min_frac=None, floor=0.0, feats="xud"):
    """Prototype of the new ``kmeans_init`` (see the library for the final version).

    ``min_frac``: a cluster with fewer than ``min_frac * steps`` points is re-seeded on a random
    member of the largest cluster (one per Lloyd iteration); ``floor``: responsibilities
    ``(1 - floor) onehot + floor / K`` for the M-step; ``feats``: cluster on "xud" =
    [x_{t-1}, u_{t-1}, x_t - x_{t-1}] (today), "xd" (no action) or "x" (x_{t-1} only)."""
    import jax.numpy as jnp
    K = spec.num_states
    N, T, D = d.obs.shape
    parts = {"x": [d.obs[:, :-1]], "xd": [d.obs[:, :-1], d.obs[:, 1:] - d.obs[:, :-1]],
             "xud": [d.trans_in, d.obs[:, 1:] - d.obs[:, :-1]]}[feats]
    pts = jnp.concatenate(parts, -1)
    valid = (jnp.arange(1, T)[None, :] < d.lengths[:, None]).reshape(-1)
    flat = pts.reshape(-1, pts.shape[-1])
    w = valid.astype(flat.dtype)
    mu = jnp.sum(flat * w[:, None], 0) / w.sum()
    sd = jnp.sqrt(jnp.sum((flat - mu) ** 2 * w[:, None], 0) / w.sum())
    z = (flat - mu) / jnp.where(sd > 1e-12, sd, 1.0)
    k_init, k_trans, k_loop = jax.random.split(key, 3)
    prob = w / w.sum()
    centers = z[jax.random.choice(k_init, z.shape[0], (K,), replace=False, p=prob)]
    m_min = (w.sum() * min_frac) if min_frac is not None else 0.0

    def lloyd(centers, k):
        dist2 = jnp.sum((z[:, None, :] - centers[None]) ** 2, -1)
        onehot = jax.nn.one_hot(jnp.argmin(dist2, -1), K) * w[:, None]
        counts = onehot.sum(0)
        new = (onehot.T @ z) / jnp.where(counts > 0, counts, 1.0)[:, None]
        new = jnp.where((counts > 0)[:, None], new, centers)
        # re-seed the smallest cluster, if too small, on a random member of the largest one
        small, large = jnp.argmin(counts), jnp.argmax(counts)
        p = onehot[:, large] / jnp.maximum(counts[large], 1.0)
        pick = z[jax.random.choice(k, z.shape[0], (), p=p)]
        return jnp.where((jnp.arange(K) == small)[:, None] & (counts[small] < m_min), pick[None],
                         new), None

    centers, _ = jax.lax.scan(lloyd, centers, jax.random.split(k_loop, num_iters))
    for _ in range(5):  # plain Lloyd iterations after the last re-seed
        dist2 = jnp.sum((z[:, None, :] - centers[None]) ** 2, -1)
        onehot = jax.nn.one_hot(jnp.argmin(dist2, -1), K) * w[:, None]
        counts = onehot.sum(0)
        new = (onehot.T @ z) / jnp.where(counts > 0, counts, 1.0)[:, None]
        centers = jnp.where((counts > 0)[:, None], new, centers)
    labels = jnp.argmin(jnp.sum((z[:, None, :] - centers[None]) ** 2, -1), -1).reshape(N, T - 1)
    hard = jax.nn.one_hot(labels, K)
    hard = (1.0 - floor) * hard + floor / K
    hard = jnp.concatenate([hard[:, :1], hard], 1)
    hard = hard * (jnp.arange(T)[None, :] < d.lengths[:, None])[..., None]
    pairwise = hard[:, :-1, :, None] * hard[:, 1:, None, :]
    template = spec.init_params(k_trans, d.pooled)
    opt_state = spec.transitions.init_opt(
        {k: v for k, v in template.items() if k.startswith("trans")}, k_trans)
    params, _ = spec.m_step(template, opt_state, d, hard, pairwise)
    return params


def draws(env, observation, num_steps, n):
    out = []
    for i in range(n):
        tr = hp.envs.random_rollouts(env, seed=1000 + i, num_rollouts=10, num_steps=num_steps,
                                     observation=observation)
        te = hp.envs.random_rollouts(env, seed=50000 + i, num_rollouts=5, num_steps=num_steps,
                                     observation=observation)
        out.append((np.asarray(tr.obs), np.asarray(tr.act), np.asarray(te.obs),
                    np.asarray(te.act)))
    return out


def pooled_linear_residual(data, trimmed=False):
    """Mean per-coordinate residual variance of one least-squares AR(1) fit
    x_t ~ [x_{t-1}, u_{t-1}, 1] pooled over all draws' training sets."""
    X, Y = [], []
    for obs, act, _, _ in data:
        X.append(np.concatenate([obs[:, :-1], act[:, :-1], np.ones(obs.shape[:2])[:, 1:, None]],
                                -1).reshape(-1, obs.shape[-1] + act.shape[-1] + 1))
        Y.append(obs[:, 1:].reshape(-1, obs.shape[-1]))
    X, Y = np.concatenate(X), np.concatenate(Y)
    W, *_ = np.linalg.lstsq(X, Y, rcond=None)
    r = Y - X @ W
    if not trimmed:
        return float(np.mean(r.var(0))), r.var(0)
    # trimmed least squares: refit on the steps whose residual is within 3 robust sd on
    # every coordinate (drops wrap jumps, bounces, clip events), twice
    for _ in range(2):
        sd = 1.4826 * np.median(np.abs(r - np.median(r, 0)), 0)
        keep = np.all(np.abs(r) <= 3 * np.maximum(sd, 1e-300), -1)
        W, *_ = np.linalg.lstsq(X[keep], Y[keep], rcond=None)
        r = Y - X @ W
    v = r[keep].var(0)
    return float(np.min(v) if trimmed == "min" else np.mean(v)), v


def summarise(values):
    v = np.asarray(values, float)
    return {"median": float(np.median(v)), "mean": float(np.mean(v)), "worst": None,
            "values": v.tolist()}


def stats(rows, key, higher_better=False):
    v = np.array([r[key] for r in rows], float)
    med = float(np.median(v))
    worst = float(np.min(v) if higher_better else np.max(v))
    ratio = worst / med if not higher_better else med - worst  # log-lik: gap in nats/step
    return med, float(np.mean(v)), worst, ratio


def parse(ap):
    """The draws benchmarks' common start: adds ``--json`` (write the results there) and
    ``--cache`` (the persistent compilation cache, on by default), parses, turns the cache on and
    prints the machine. Returns the arguments."""
    ap.add_argument("--json", default=None)
    ap.add_argument("--cache", default="/tmp/jax_cache_bench_draws")
    args = ap.parse_args()
    if args.cache:
        hp.enable_compilation_cache(args.cache)
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
          f"jax {jax.__version__}, hybrid_ppl from {os.path.dirname(hp.__file__)}")
    return args


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--settings", nargs="+", default=["pend-trig-5"],
                    help=f"any of {list(SETTINGS)} or 'all' (the six protocol settings)")
    ap.add_argument("--draws", type=int, default=20)
    ap.add_argument("--restarts", type=int, nargs="+", default=[1])
    ap.add_argument("--iters", type=int, default=100)
    ap.add_argument("--noise-scale", type=float, default=None)
    ap.add_argument("--noise-dof", type=float, default=None)
    ap.add_argument("--weight-precision", type=float, default=None)
    ap.add_argument("--ridge", default=None, choices=["absolute", "relative"],
                    help="GaussianRegression(ridge=...): the ridge in the data's units or in "
                         "each feature's mean square")
    ap.add_argument("--noise", default=None, choices=["full", "diag"])
    ap.add_argument("--rel-noise", type=float, default=None)
    ap.add_argument("--rel-dof", type=float, default=10.0)
    ap.add_argument("--trimmed", default=None, choices=["mean", "min"],
                    help="s2 from a trimmed (outlier-robust) pooled linear fit: the mean or the "
                    "min of its per-coordinate residual variances")
    ap.add_argument("--heldback", type=int, default=0,
                    help="also run the held-back restart rule with this many EM iterations of "
                    "continuation on all 10 sequences (0: off)")
    ap.add_argument("--init-min-frac", type=float, default=None,
                    help="prototype init: re-seed clusters smaller than this fraction of steps")
    ap.add_argument("--init-floor", type=float, default=0.0,
                    help="prototype init: responsibilities (1-e) onehot + e/K for the M-step")
    ap.add_argument("--init-feats", default="xud", choices=["xud", "xd", "x"])
    ap.add_argument("--cross", action="store_true",
                    help="also score every fit (first seed) on every draw's test set")
    ap.add_argument("--link-steps", type=int, default=None,
                    help="Adam steps per transition M-step (Neural num_steps)")
    ap.add_argument("--link-scale", type=float, default=None,
                    help="prior std of the link's weights (Neural weight_scale)")
    ap.add_argument("--link", default="neural", choices=["neural", "linear", "skip"],
                    help="the link's kind (linear: hp.components.Linear; skip: the neural "
                    "link plus a linear term, the prototype SkipNeural)")
    ap.add_argument("--link-lr", type=float, default=None, help="the link's Adam step size")
    ap.add_argument("--link-batch", type=int, default=None,
                    help="the link's mini-batch size (0: full batch)")
    ap.add_argument("--shrink", type=float, default=None,
                    help="the dynamics prior's shrinkage (pseudo-observations of the pooled "
                         "linear fit; 0: none)")
    ap.add_argument("--degree", type=int, default=1,
                    help="dynamics polynomial in [x, u] of this degree "
                    "(hp.PolynomialAutoRegressive; 1: the linear AutoRegressive)")
    ap.add_argument("--clip", type=float, default=1.0,
                    help="forecast states stay in the training range widened by this fraction "
                    "of its width (the library's default 1.0; 0: the training range itself)")
    ap.add_argument("--limits", action="store_true",
                    help="forecast states also stay inside the system's state limits "
                    "(bounds=hp.envs.limits(env, observation))")
    ap.add_argument("--angles", action="store_true",
                    help="the system's periodic columns as RARHMM(angles=...): the wrapped "
                         "angle's increments")
    ap.add_argument("--label", default=None)
    args = parse(ap)
    if args.init_min_frac is not None or args.init_floor or args.init_feats != "xud":
        import functools

        from hybrid_ppl.fit import em
        em.kmeans_init = functools.partial(kmeans_minsize, min_frac=args.init_min_frac,
                                           floor=args.init_floor, feats=args.init_feats)
    names = list(SETTINGS)[:6] if args.settings == ["all"] else args.settings
    label = args.label or "defaults"
    print(f"config: {label}  {vars(args)}")
    results = {}
    for name in names:
        env, observation, K, hidden, T, horizons = SETTINGS[name]
        t0 = time.perf_counter()
        data = draws(env, observation, T, args.draws)
        D, U = data[0][0].shape[-1], data[0][1].shape[-1]
        box = {"clip": args.clip,
               "bounds": hp.envs.limits(env, observation) if args.limits else None}
        # every fit is also scored on ALL draws' test sets pooled (5 * draws rollouts), which
        # averages out how hard one 5-rollout test set is: what is left is the fit's variability
        co = np.concatenate([x[2] for x in data])
        ca = np.concatenate([x[3] for x in data])
        prior = hp.AutoRegressive().prior
        upd = {}
        if args.noise_scale is not None:
            upd["noise_scale"] = args.noise_scale
        if args.noise_dof is not None:
            upd["noise_dof"] = args.noise_dof
        if args.noise is not None:
            upd["noise"] = args.noise
        if args.weight_precision is not None:
            upd["weight_precision"] = args.weight_precision
        if args.ridge is not None:
            upd["ridge"] = args.ridge
        s2, s2_dims = pooled_linear_residual(data, trimmed=args.trimmed)
        if args.rel_noise is not None:
            upd["noise_scale"] = args.rel_noise * args.rel_dof * s2
            upd["noise_dof"] = args.rel_dof + 1.0
        if args.shrink is not None:
            upd["shrinkage"] = args.shrink
        prior = replace(prior, **upd)
        link = {k: v for k, v in (("num_steps", args.link_steps),
                                  ("weight_scale", args.link_scale),
                                  ("learning_rate", args.link_lr)) if v is not None}
        if args.link_batch is not None:
            link["batch_size"] = args.link_batch or None
        kinds = {"neural": hp.components.Neural, "skip": SkipNeural,
                 "linear": lambda hidden, **kw: hp.components.Linear(**kw)}
        trans = kinds[args.link](hidden=hidden, **link)
        angles = angles_of(env, observation) if args.angles else ()
        spec = hp.RARHMM(K, D, U, transitions=trans, dynamics=dynamics(prior, args.degree),
                         angles=angles)
        t_data = time.perf_counter() - t0
        per_restart = []  # [r][i] -> dict
        t1 = time.perf_counter()
        for r in range(max(args.restarts)):
            fits = hp.fit_em_many(spec, [(o, a) for o, a, _, _ in data], num_iters=args.iters,
                                  restarts=1, seed=r, progress=False)
            rows = []
            for f, (_, _, to, ta) in zip(fits, data, strict=True):
                nm = f.nmse(to, ta, horizons=horizons, **box)
                ll = float(f.log_likelihood(to, ta).sum() / (to.shape[0] * to.shape[1]))
                cnm = f.nmse(co, ca, horizons=horizons, **box)
                cll = float(f.log_likelihood(co, ca).sum() / (co.shape[0] * co.shape[1]))
                rows.append({"objective": float(f.history[-1]), "ll": ll, "c_ll": cll,
                             **{f"h{h}": float(v) for h, v in nm.items()},
                             **{f"c_h{h}": float(v) for h, v in cnm.items()}})
            per_restart.append(rows)
            if r == 0 and args.cross:  # every fit on every draw's test set
                H = horizons[-1]
                M = np.array([[f.nmse(x[2], x[3], horizons=[H], **box)[H] for x in data]
                              for f in fits])
                by_test, by_fit = np.median(M, 0), np.median(M, 1)
                print(f"cross ({name}, seed 0): h={horizons[-1]} NMSE of fit i on test set j; "
                      f"median over fits per test set {by_test.min():.3g}-{by_test.max():.3g} "
                      f"(worst test sets {np.argsort(by_test)[::-1][:3].tolist()}), median "
                      f"over test sets per fit {by_fit.min():.3g}-{by_fit.max():.3g}")
            if r == 0:
                t_first = time.perf_counter() - t1
        heldback = []  # per draw: the held-back rule's final fit (max restarts)
        if args.heldback:
            R = max(args.restarts)
            scores, cands = np.full((R, args.draws), -np.inf), []
            for r in range(R):  # restarts on the first 8 training sequences
                fits8 = hp.fit_em_many(spec, [(o[:8], a[:8]) for o, a, _, _ in data],
                                       num_iters=args.iters, restarts=1, seed=r,
                                       progress=False)
                for i, (f, (o, a, _, _)) in enumerate(zip(fits8, data, strict=True)):
                    sc = float(f.log_likelihood(o[8:], a[8:]).sum())
                    scores[r, i] = sc if np.isfinite(sc) else -np.inf
                cands.append(fits8)
            for i, (o, a, to, ta) in enumerate(data):
                best = cands[int(np.argmax(scores[:, i]))][i]
                # continue the chosen restart on all 10 sequences
                f = hp.fit_em(spec, o, a, init=best, num_iters=args.heldback, progress=False)
                nm = f.nmse(to, ta, horizons=horizons, **box)
                cnm = f.nmse(co, ca, horizons=horizons, **box)
                heldback.append({
                    "objective": float(f.history[-1]),
                    "ll": float(f.log_likelihood(to, ta).sum() / (to.shape[0] * to.shape[1])),
                    "c_ll": float(f.log_likelihood(co, ca).sum() / (co.shape[0] * co.shape[1])),
                    **{f"h{h}": float(v) for h, v in nm.items()},
                    **{f"c_h{h}": float(v) for h, v in cnm.items()}})
        t_fit = time.perf_counter() - t1
        hs = (horizons[2], horizons[-1])
        print(f"\n### {name}: {env} {observation}, K={K}, D={D}, {args.draws} draws, "
              f"prior {prior}, pooled linear residual var {s2:.3g} (per dim "
              f"{" ".join(f"{v:.2g}" for v in s2_dims)})\n"
              f"data {t_data:.1f} s, first fit_em_many (compile+run+eval) {t_first:.1f} s, "
              f"all {t_fit:.1f} s")
        print(f"| restarts | h={hs[0]} median | mean | worst | worst/med | h={hs[1]} median | mean "
              "| worst | worst/med | ll/step median | mean | worst | med-worst |")
        print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
        results[name] = {"prior": str(prior), "s2": s2, "restarts": {}}
        common_lines = []
        for R in args.restarts:
            chosen = []
            for i in range(args.draws):
                cands = [per_restart[r][i] for r in range(R)]
                scores = [c["objective"] if np.isfinite(c["objective"]) else -np.inf
                          for c in cands]
                chosen.append(cands[int(np.argmax(scores))])
            cells = []
            for key, hb in ((f"h{hs[0]}", False), (f"h{hs[1]}", False), ("ll", True)):
                med, mean, worst, ratio = stats(chosen, key, hb)
                fmt = "{:.3g}" if not hb else "{:.2f}"
                cells += [fmt.format(med), fmt.format(mean), fmt.format(worst),
                          f"{ratio:.2f}"]
            print(f"| {R} | " + " | ".join(cells) + " |")
            c = [stats(chosen, k, hb) for k, hb in ((f"c_h{hs[1]}", False), ("c_ll", True))]
            common_lines.append(f"| {R} | {c[0][0]:.3g} | {c[0][1]:.3g} | {c[0][2]:.3g} | "
                                f"{c[0][3]:.2f} | {c[1][0]:.2f} | {c[1][1]:.2f} | {c[1][2]:.2f} |")
            results[name]["restarts"][R] = chosen
        print(f"\nsame fits, each scored on all {args.draws} test sets pooled "
              f"({5 * args.draws} rollouts): fit variability only\n"
              f"| restarts | h={hs[1]} median | mean | worst | worst/med | ll/step median | mean "
              "| worst |\n|---|---|---|---|---|---|---|---|")
        print("\n".join(common_lines))
        if heldback:
            R = max(args.restarts)
            cells = []
            for key, hb in ((f"h{hs[0]}", False), (f"h{hs[1]}", False), ("ll", True)):
                med, mean, worst, ratio = stats(heldback, key, hb)
                fmt = "{:.3g}" if not hb else "{:.2f}"
                cells += [fmt.format(med), fmt.format(mean), fmt.format(worst), f"{ratio:.2f}"]
            c = [stats(heldback, k, hb) for k, hb in ((f"c_h{hs[1]}", False), ("c_ll", True))]
            print(f"\nheld-back rule ({R} restarts on 8 sequences, best by log-lik of the 2 held "
                  f"back, then {args.heldback} EM iterations on all 10):\n"
                  f"| rule | h={hs[0]} median | mean | worst | worst/med | h={hs[1]} median | mean "
                  "| worst | worst/med | ll median | mean | worst | med-worst |\n"
                  + "|---" * 13 + "|\n"
                  f"| held-back {R} | " + " | ".join(cells) + " |\n"
                  f"pooled test sets: h25 median {c[0][0]:.3g} mean {c[0][1]:.3g} worst "
                  f"{c[0][2]:.3g} ({c[0][3]:.2f}x); ll median {c[1][0]:.2f} mean {c[1][1]:.2f} "
                  f"worst {c[1][2]:.2f}")
            results[name]["heldback"] = heldback
        results[name]["all_restarts"] = per_restart
        if args.json:  # after every setting, so a long run leaves partial results
            with open(args.json, "w") as fh:
                json.dump({"label": label, "args": vars(args), "results": results}, fh)


if __name__ == "__main__":
    main()
