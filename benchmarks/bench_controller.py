"""Hybrid-controller step latency: one belief update + regime choice + action, per step.

Three numbers per stored fit (``results/distill/fits/*.npz``, from ``hybrid-ppl distill``):
"in scan" is the cost per step inside a compiled ``lax.scan`` over a 500-step trajectory (what a
JAX rollout or an on-board compiled loop pays); "from Python" is one ``ctrl.step`` call per step
from a Python loop (dispatch overhead included; JAX's asynchronous dispatch lets the next call's
dispatch overlap the previous step's execution); "gym loop" is the same with the action read back
to NumPy every step (``np.asarray(u)``, what a gymnasium loop pays: it waits for every step).
Both Python numbers are the best of 100 loops of 100 steps: short loops, so that on a shared
machine the best one ran without being preempted. Compile time of the Python-callable step (its
first call) is separate.

    .venv/bin/python benchmarks/bench_controller.py [--fits results/distill/fits]
"""

import argparse
import time
from pathlib import Path

import jax
import numpy as np

import hybrid_ppl as hp
from hybrid_ppl import envs
from hybrid_ppl.experiments import distill


def python_loop_us(ctrl, x, sync: bool, repeats: int = 100, steps: int = 100) -> float:
    """Microseconds per ``ctrl.step`` from a Python loop (``sync``: and ``np.asarray(u)``), the
    best of ``repeats`` loops of ``steps`` steps."""
    best = np.inf
    for _ in range(repeats):
        carry = ctrl.init()
        t0 = time.perf_counter()
        for _ in range(steps):
            u, carry = ctrl.step(carry, x)
            if sync:
                np.asarray(u)
        jax.block_until_ready(carry)
        best = min(best, (time.perf_counter() - t0) / steps)
    return best * 1e6


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--fits", default="results/distill/fits")
    args = ap.parse_args()
    hp.enable_x64()
    paths = sorted(Path(args.fits).glob("*.npz"))
    if not paths:
        raise SystemExit(f"no fits in {args.fits}: run `hybrid-ppl distill` first")
    print("| fit | K | D | controller features | compile s | in scan us/step | "
          "from Python us/step | gym loop us/step |")
    print("|---|---|---|---|---|---|---|---|")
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
        in_scan = distill.latency(ctrl, x)["in_scan_us"]
        call, gym = python_loop_us(ctrl, x, sync=False), python_loop_us(ctrl, x, sync=True)
        G = fit.spec.controls.num_features(fit.spec.obs_dim)
        print(f"| {path.stem} | {fit.spec.num_states} | {fit.spec.obs_dim} | {G} | "
              f"{compile_s:.2f} | {in_scan:.1f} | {call:.0f} | {gym:.0f} |", flush=True)


if __name__ == "__main__":
    main()
