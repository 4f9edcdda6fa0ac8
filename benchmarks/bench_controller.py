"""Hybrid-controller step latency: one belief update + regime choice + action, per step.

Two numbers per stored fit (``results/distill/fits/*.npz``, from ``hybrid-ppl distill``):
"in scan" is the cost per step inside a compiled ``lax.scan`` over a 500-step trajectory (what a
JAX rollout or an on-board compiled loop pays); "from Python" is one jitted ``ctrl.step`` call
per step from a Python loop (what a gymnasium loop pays: dispatch overhead included). Compile
time of the Python-callable step is separate.

    .venv/bin/python benchmarks/bench_controller.py [--fits results/distill/fits]
"""

import argparse
import time
from pathlib import Path

import numpy as np

import hybrid_ppl as hp
from hybrid_ppl import envs
from hybrid_ppl.experiments import distill


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--fits", default="results/distill/fits")
    args = ap.parse_args()
    hp.enable_x64()
    paths = sorted(Path(args.fits).glob("*.npz"))
    if not paths:
        raise SystemExit(f"no fits in {args.fits}: run `hybrid-ppl distill` first")
    print("| fit | K | D | controller features | compile s | in scan us/step | "
          "from Python us/step |")
    print("|---|---|---|---|---|---|---|")
    for path in paths:
        fit = hp.FitResult.load(path)
        system = path.stem.split("-")[0]
        ctrl = hp.HybridController(fit, umax=float(envs.get_system(system).Params().umax))
        x = np.zeros(fit.spec.obs_dim)
        x[0 if system == "pendulum" else 1] = 1.0
        t0 = time.perf_counter()
        u, _ = ctrl.step(ctrl.init(), x)
        u.block_until_ready()
        compile_s = time.perf_counter() - t0
        lat = distill.latency(ctrl, x)
        G = fit.spec.controls.num_features(fit.spec.obs_dim)
        print(f"| {path.stem} | {fit.spec.num_states} | {fit.spec.obs_dim} | {G} | "
              f"{compile_s:.2f} | {lat['in_scan_us']:.1f} | {lat['python_call_us']:.0f} |")


if __name__ == "__main__":
    main()
