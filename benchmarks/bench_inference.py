"""Benchmark of the inference core: batched filter and smoother, sequential vs parallel.

Time-varying transitions ``(N, T-1, K, K)``, ragged ``lengths`` (all = T), float64, CPU.
The public batch functions are wrapped in ``jax.jit`` as the EM iteration does (so the host-side
value checks are skipped); compile time is measured separately from the steady-state time
(best of several repetitions). "E-step" is the smoother with ``sum_pairwise=True``, the call
the EM makes. Run:
``python benchmarks/bench_inference.py [--quick] [--sequential]``.
"""

from __future__ import annotations

import argparse
import os
import platform
import subprocess
import time

import jax
import jax.numpy as jnp

import hybrid_ppl
from hybrid_ppl import inference as inf

SIZES = [(10, 250), (100, 1000), (1000, 1000)]
PARALLEL_MAX_BYTES = 1.5e9  # skip parallel runs whose (N, T/2, K, K, K) temporaries exceed this


def make_inputs(key, N, T, K):
    k1, k2, k3 = jax.random.split(key, 3)
    lp = jax.nn.log_softmax(jax.random.normal(k1, (N, K)))
    lt = jax.nn.log_softmax(jax.random.normal(k2, (N, T - 1, K, K)), axis=-1)
    ll = 3.0 * jax.random.normal(k3, (N, T, K))
    return lp, lt, ll, jnp.full((N,), T, jnp.int32)


def timeit(f, args, min_total=0.5, max_reps=200):
    t0 = time.perf_counter()
    jax.block_until_ready(f(*args))
    compile_s = time.perf_counter() - t0
    best = float("inf")
    reps, total = 0, 0.0
    while reps < max_reps and (total < min_total or reps < 3):
        t0 = time.perf_counter()
        jax.block_until_ready(f(*args))
        dt = time.perf_counter() - t0
        best, total, reps = min(best, dt), total + dt, reps + 1
    return compile_s, best


def cpu_model():
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True).stdout
        return next(ln.split(":", 1)[1].strip() for ln in out.splitlines() if "Model name" in ln)
    except (OSError, StopIteration):
        return platform.processor() or "unknown"


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="only N x T = 10 x 250")
    ap.add_argument("--sequential", action="store_true", help="skip the parallel rows")
    args = ap.parse_args()
    hybrid_ppl.enable_x64()
    sizes = SIZES[:1] if args.quick else SIZES
    kinds = ("filter", "smoother", "E-step")
    fns = {}
    for method, filt, smooth in (
        ("sequential", inf.filter_batch, inf.smoother_batch),
        ("parallel", inf.parallel_filter_batch, inf.parallel_smoother_batch),
    ):
        fns[(method, "filter")] = jax.jit(filt)
        fns[(method, "smoother")] = jax.jit(smooth)
        fns[(method, "E-step")] = jax.jit(lambda *a, f=smooth: f(*a, sum_pairwise=True))
    print(
        f"# {cpu_model()}, {jax.device_count()} x {jax.devices()[0].platform}, "
        f"jax {jax.__version__}, float64, load average {os.getloadavg()[0]:.1f} at start"
    )
    head = " | ".join(f"{k} compile s | {k} ms | {k} ns/step" for k in kinds)
    print(f"| method | K | N x T | {head} |")
    print("|---" * (3 + 3 * len(kinds)) + "|")
    for method in ("sequential",) if args.sequential else ("sequential", "parallel"):
        for K in (5, 10):
            for N, T in sizes:
                if method == "parallel" and N * T / 2 * K**3 * 8 > PARALLEL_MAX_BYTES:
                    print(f"| {method} | {K} | {N} x {T} | skipped (memory) |" + " |" * 8)
                    continue
                x = make_inputs(jax.random.key(0), N, T, K)
                row = [method, str(K), f"{N} x {T}"]
                for what in kinds:
                    c, t = timeit(fns[(method, what)], x)
                    row += [f"{c:.2f}", f"{t * 1e3:.3f}", f"{t / (N * T) * 1e9:.0f}"]
                print("| " + " | ".join(row) + " |", flush=True)
                del x
    print(f"# load average {os.getloadavg()[0]:.1f} at the end")


if __name__ == "__main__":
    main()
