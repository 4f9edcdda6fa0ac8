"""EM benchmark (issue 3): pendulum, trig observations, 10 rollouts x 250 steps, K=5, neural
transitions (one hidden layer of 24). Prints compile time, time per EM iteration after compile,
and the held-out log likelihood per step on 5 fresh rollouts after 50 iterations.

    .venv/bin/python benchmarks/bench_em.py [--iters 50] [--steps 20] [--restarts 1]
"""

import argparse
import platform
import time

import jax
import numpy as np

import hybrid_ppl as hp
from hybrid_ppl.fit.em import em_step, init_state, kmeans_init

hp.enable_x64()


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--iters", type=int, default=50)
    ap.add_argument("--steps", type=int, default=None, help="Adam steps per transition M-step")
    ap.add_argument("--lr", type=float, default=None, help="Adam learning rate")
    ap.add_argument("--batch", type=int, default=None, help="transition mini-batch size")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()

    train = hp.envs.random_rollouts("pendulum", seed=args.seed, num_rollouts=10, num_steps=250,
                                    observation="trig")
    test = hp.envs.random_rollouts("pendulum", seed=args.seed + 1000, num_rollouts=5,
                                   num_steps=250, observation="trig")
    kw = {} if args.steps is None else {"num_steps": args.steps}
    kw.update({} if args.lr is None else {"learning_rate": args.lr})
    kw.update({} if args.batch is None else {"batch_size": args.batch})
    spec = hp.RARHMM(5, 3, 1, transitions=hp.components.Neural((24,), **kw))
    d = spec.design(spec.batch(train.obs, train.act))

    params = jax.jit(lambda k: kmeans_init(spec, d, k))(jax.random.key(args.seed))
    state = init_state(spec, params, jax.random.key(args.seed + 1), 10**9)
    step = jax.jit(lambda s: em_step(spec, d, 0.0, s))
    t0 = time.perf_counter()
    compiled = step.lower(state).compile()
    compile_s = time.perf_counter() - t0
    state, _ = compiled(state)
    jax.block_until_ready(state)
    times, hist = [], []
    for _ in range(args.iters - 1):
        t0 = time.perf_counter()
        state, obj = compiled(state)
        jax.block_until_ready(state)
        times.append(time.perf_counter() - t0)
        hist.append(float(obj))
    fit = hp.FitResult(spec=spec, params=state.params, history=np.array(hist),
                       input_stats=d.input_stats)
    T = test.obs.shape[1]
    ll = fit.log_likelihood(test.obs, test.act).sum() / (test.obs.shape[0] * T)
    ll_train = fit.log_likelihood(train.obs, train.act).sum() / (10 * T)
    print(f"machine: {platform.processor() or platform.machine()}, {jax.device_count()} "
          f"{jax.devices()[0].platform} device(s), jax {jax.__version__}")
    print("| quantity | value |\n|---|---|")
    print(f"| compile (one EM iteration) | {compile_s:.2f} s |")
    print(f"| time per EM iteration (median of {len(times)}) | {1e3 * np.median(times):.2f} ms |")
    print(f"| time per EM iteration (min) | {1e3 * np.min(times):.2f} ms |")
    print(f"| train log-lik per step after {args.iters} iters | {ll_train:.3f} |")
    print(f"| held-out log-lik per step (5 x 250) | {ll:.3f} |")
    print(f"| objective non-decreasing | {bool(np.all(np.diff(hist) >= -1e-8 * abs(hist[-1])))} |")

    # held-out log likelihood: 6 fresh test sets x 3 initialisation seeds, restarts 1 and 4
    tests = [test] + [hp.envs.random_rollouts("pendulum", seed=args.seed + 2000 + s,
                                              num_rollouts=5, num_steps=250, observation="trig")
                      for s in range(5)]
    for restarts in (1, 4):
        rows = []
        for seed in range(3):
            f = spec.fit(train.obs, train.act, num_iters=args.iters, restarts=restarts, tol=0.0,
                         seed=seed, progress=False)
            rows.append([f.log_likelihood(t.obs, t.act).sum() / (5 * T) for t in tests])
        rows = np.array(rows)
        print(f"| held-out log-lik/step, restarts={restarts}: mean over 6 test sets x 3 seeds | "
              f"{rows.mean():.3f} (per test set: {', '.join(f'{v:.2f}' for v in rows.mean(0))};"
              f" per seed: {', '.join(f'{v:.2f}' for v in rows.mean(1))}) |")

    # the public API end to end (compiled programs are cached: time the second call)
    for restarts in (1, 4):
        for _ in range(2):
            f = spec.fit(train.obs, train.act, num_iters=args.iters, restarts=restarts, tol=0.0,
                         seed=args.seed, progress=False)
        print(f"| spec.fit, {args.iters} iters, restarts={restarts} (vmapped), cached compile | "
              f"{f.seconds:.3f} s = {1e3 * f.seconds / args.iters:.2f} ms/iter |")


if __name__ == "__main__":
    main()
