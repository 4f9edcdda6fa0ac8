"""First-fit latency: compilations and wall time of the public calls in a fresh process, with and
without JAX's persistent compilation cache (``hp.enable_compilation_cache``).

Each configuration runs in its own Python process (so nothing is cached in memory):
  cold    no persistent cache
  fill    persistent cache enabled, empty directory (what a first run of the CLI pays)
  warm    persistent cache enabled, filled by the run before

    .venv/bin/python benchmarks/bench_compile.py [--states 5 9] [--iters 100]
"""

import argparse
import json
import os
import subprocess
import sys
import tempfile

CHILD = r"""
import json, sys, time
import jax, jax.monitoring
import hybrid_ppl as hp
hp.enable_x64()
cache, K, iters = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
if cache != "-":
    hp.enable_compilation_cache(cache)
n = {"compiles": 0, "compile_s": 0.0}
def listen(event, secs, **kw):
    if event == "/jax/core/compile/backend_compile_duration":
        n["compiles"] += 1; n["compile_s"] += secs
jax.monitoring.register_event_duration_secs_listener(listen)
data = [hp.envs.random_rollouts("pendulum", seed=s, num_rollouts=10, num_steps=250,
                                observation="trig") for s in (0, 1)]
test = hp.envs.random_rollouts("pendulum", seed=99, num_rollouts=5, observation="trig")
spec = hp.RARHMM(K, 3, 1)
rows = []
for label, train in (("first fit", data[0]), ("refit, new data", data[1])):
    c0, s0, t0 = n["compiles"], n["compile_s"], time.perf_counter()
    fit = spec.fit(train, num_iters=iters, tol=0.0, progress=False)
    fit.nmse(test, horizons=[1, 10, 25])
    rows.append(dict(call=label + " + nmse", wall_s=time.perf_counter() - t0,
                     compiles=n["compiles"] - c0, compile_s=n["compile_s"] - s0))
print(json.dumps(rows))
"""


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--states", type=int, nargs="+", default=[5, 9])
    ap.add_argument("--iters", type=int, default=100)
    args = ap.parse_args()
    print("| K | process | call | wall s | compilations | compile s |")
    print("|---|---|---|---|---|---|")
    for K in args.states:
        with tempfile.TemporaryDirectory() as cache:
            for mode, path in (("cold", "-"), ("fill", cache), ("warm", cache)):
                out = subprocess.run([sys.executable, "-c", CHILD, path, str(K), str(args.iters)],
                                     capture_output=True, text=True, env=dict(os.environ))
                if out.returncode:
                    sys.exit(out.stderr[-3000:])
                for r in json.loads(out.stdout.strip().splitlines()[-1]):
                    print(f"| {K} | {mode} | {r['call']} | {r['wall_s']:.1f} | {r['compiles']} "
                          f"| {r['compile_s']:.1f} |")


if __name__ == "__main__":
    main()
