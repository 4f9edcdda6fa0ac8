"""How much the identification study's numbers depend on its one test set, per model family.

The study (``hybrid-ppl sysid``) scores 24 fits on ONE test set of 5 rollouts, as the paper did.
Here the same 24 fits per (task, model, size) -- the study's pool, splits, seeds and settings --
are scored on the study's test set (seed 1) and on ``--test-sets`` independent test sets of the
same size (5 x 250, seeds ``100 + j``). Per model: the 24-split mean h-step NMSE on the study's
test set, the median / best / worst of that mean over the independent test sets, how often the
rAR-HMM's mean is below the model's on the same test set, and the h-step NMSE of each fit on its
OWN training rollouts (the generalisation gap).

    .venv/bin/python benchmarks/bench_testsets.py                       # both trig tasks
    .venv/bin/python benchmarks/bench_testsets.py --tasks pendulum-trig --models rarhmm:9 fnn:128
"""

from __future__ import annotations

import argparse
import json
import platform
import time

import jax
import numpy as np

import hybrid_ppl as hp
from hybrid_ppl.experiments import figures, sysid

hp.enable_x64()

#: The study's best size per family on these tasks (results/sysid/table.md).
DEFAULT_MODELS = {
    "pendulum-trig": ["rarhmm:9", "quadratic:9", "arhmm:9", "fnn:128", "gp:0"],
    "cartpole-trig": ["rarhmm:9", "quadratic:9", "arhmm:9", "fnn:512", "gp:0"],
    "pendulum-joint": ["rarhmm:5", "arhmm:7", "fnn:512", "gp:0"],
    "cartpole-joint": ["rarhmm:7", "arhmm:9", "fnn:512", "gp:0"],
}


def scores(fits, obs, act, horizons, em: bool, t: sysid.Task):
    """(num_fits, len(horizons)) mode-rollout NMSE of every fit on (obs, act), bounded as in the
    study: the task's ``clip`` (the baselines carry theirs in their spec) and limits."""
    clip = {"clip": t.clip} if em else {}
    rows = [f.nmse(obs, act, horizons=horizons, bounds=t.bounds(), **clip)
            for f in fits]  # one forecast per fit
    return np.array([[r[h] for h in horizons] for r in rows])


def oracle_nmse(fit, obs, act, h: int, t: sysid.Task) -> float:
    """NMSE at horizon ``h`` of a rollout that follows the regimes of the Viterbi path of the TRUE
    test data (unavailable to a forecaster): what the fit's local dynamics can do when the
    regime choice is right. Bounded like the study's forecasts (the task's ``clip`` and
    limits); mean over sequences, the protocol's per-sequence normalisation."""
    m = fit.dynamics_matrices()
    A, B, c = m["A"][:, 0], m["B"], m["c"]
    z = fit.most_likely_states(obs, act)  # z[n, t] generates x_t from x_{t-1}
    out = []
    for n in range(obs.shape[0]):
        T = obs.shape[1]
        x = obs[n, :T - h].copy()  # one forecast per start s
        for j in range(h):
            k = z[n, j + 1:T - h + j + 1]
            x = np.einsum("sij,sj->si", A[k], x) + np.einsum("sij,sj->si", B[k],
                                                             act[n, j:T - h + j]) + c[k]
            x = np.asarray(fit.input_stats.bound(x, t.clip, t.bounds()))
        y = obs[n, h:]
        out.append(np.sum((y - x) ** 2) / np.sum((y - y.mean(0)) ** 2))
    return float(np.mean(out))


def run_task(task: str, models, num_sets: int, horizons, num_splits: int) -> dict:
    protocol = sysid.FULL
    t = sysid.TASKS[task]
    pool, test, idx = sysid.task_data(task, protocol)
    obs, act = sysid._arrays(pool, t)
    sets = [sysid._arrays(test, t)] + [
        sysid._arrays(hp.envs.random_rollouts(t.env, seed=100 + j, num_rollouts=protocol.num_test,
                                              num_steps=protocol.test_steps,
                                              observation=t.observation), t)
        for j in range(num_sets)]
    out = {}
    for m in models:
        name, size = m.split(":")
        spec = sysid.family(name, int(size), task, obs.shape[-1], act.shape[-1], protocol)
        em = isinstance(spec, sysid.EM)
        t0 = time.perf_counter()
        # a wrapped baseline is fitted with the task's box (a wrapped HMM's spec has the angles)
        box = {"bounds": t.bounds()} if name in sysid.WRAPPED and name not in sysid.HMMS else {}
        fits = spec.fit_many([(obs[i], act[i]) for i in idx[:num_splits]],
                             seed=protocol.fit_seed, **box)
        fit_s = time.perf_counter() - t0
        per_set = np.stack([scores(fits, o, a, horizons, em, t)
                            for o, a in sets])  # (S, F, H)
        train = np.array([scores([f], obs[i], act[i], horizons, em, t)[0]
                          for f, i in zip(fits, idx[:num_splits], strict=True)])  # (F, H)
        out[m] = {"per_set": per_set.tolist(), "train": train.tolist(), "fit_seconds": fit_s}
        dyn = spec.spec.dynamics if em else None
        if em and dyn.lags == 1 and getattr(dyn, "degree", 1) == 1 and not spec.spec.angles:
            # a linear rollout of the state itself
            out[m]["oracle_per_set"] = [
                [oracle_nmse(f, o, a, horizons[-1], t) for f in fits]
                for o, a in sets]  # (S, F) at the last horizon
        print(f"  {task} {m}: fitted in {fit_s:.0f} s", flush=True)
    return out


def table(task: str, res: dict, horizons) -> str:
    ref = next((m for m in res if m.startswith("rarhmm")), None)
    paper = figures.paper()["nmse"].get(task, {})
    lines = [f"#### {task}", "",
             "| model | h | paper | study test set: mean (worst split) | other test sets: "
             "median / best / worst of the mean | rAR-HMM lower on | own training rollouts: mean | "
             "Viterbi-regime rollout: study / median of others |",
             "|---|---|---|---|---|---|---|---|"]
    for m, r in res.items():
        per_set = np.asarray(r["per_set"])  # (S, F, H)
        means = per_set.mean(1)  # (S, H)
        for j, h in enumerate(horizons):
            others = means[1:, j]
            oracle = "-"
            if "oracle_per_set" in r and j == len(horizons) - 1:
                o = np.asarray(r["oracle_per_set"]).mean(1)
                oracle = f"{o[0]:.3g} / {np.median(o[1:]):.3g}"
            if ref is not None and m != ref:
                wins = np.asarray(res[ref]["per_set"]).mean(1)[:, j] < means[:, j]
                win = f"{int(wins.sum())}/{len(wins)}"
            else:
                win = "-"
            family = sysid.LABELS[m.split(":")[0]]
            pv = paper.get(family, {}).get(str(h))
            pv = "-" if pv is None else f"{pv:.3g}"
            lines.append(
                f"| {m} | {h} | {pv} | {means[0, j]:.3g} ({per_set[0, :, j].max():.3g}) | "
                f"{np.median(others):.3g} / {others.min():.3g} / {others.max():.3g} | {win} | "
                f"{np.mean(np.asarray(r['train'])[:, j]):.3g} | {oracle} |")
    return "\n".join(lines)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--tasks", nargs="+", default=["pendulum-trig", "cartpole-trig"],
                    choices=list(DEFAULT_MODELS))
    ap.add_argument("--models", nargs="+", default=None,
                    help="model:size items (default: the study's best size per family)")
    ap.add_argument("--test-sets", type=int, default=20)
    ap.add_argument("--splits", type=int, default=24)
    ap.add_argument("--horizons", type=int, nargs="+", default=[10, 25])
    ap.add_argument("--json", default=None)
    ap.add_argument("--cache", default="/tmp/jax_cache_bench_testsets")
    args = ap.parse_args()
    if args.cache:
        jax.config.update("jax_compilation_cache_dir", args.cache)
    print(f"machine: {platform.processor() or platform.machine()}, {jax.devices()[0]}, "
          f"jax {jax.__version__}")
    results = {}
    for task in args.tasks:
        res = run_task(task, args.models or DEFAULT_MODELS[task], args.test_sets,
                       args.horizons, args.splits)
        results[task] = res
        print(table(task, res, args.horizons), flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"args": vars(args), "results": results}, f)


if __name__ == "__main__":
    main()
