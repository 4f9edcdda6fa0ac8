"""EM (MAP) for the rAR-HMM: E-step = forward-backward smoother; M-step = closed-form MAP for
the conjugate blocks and monotone Adam steps for recurrent transitions.

Restarts are vmapped into one compiled program; the loop runs ``chunk`` iterations per compiled
call (``lax.scan``), so the host syncs once per chunk (progress bar, tolerance, divergence),
not once per iteration, and the loop never re-traces.
"""

from __future__ import annotations

import functools
import logging
import time
import warnings
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from .. import inference
from ..components.regression import overrides_below
from ..config import require_x64
from ..model import RARHMM, Design

logger = logging.getLogger("hybrid_ppl")


class EMState(NamedTuple):
    params: dict  # the current estimate (output of the last M-step)
    prev: dict  # the estimate before it, whose objective is ``objective``
    opt_state: object  # the transitions' M-step state (see ``init_opt``)
    objective: jax.Array  # objective of ``prev``: the last finite one (-inf before any)
    done: jax.Array  # converged, diverged or out of iterations
    converged: jax.Array
    diverged: jax.Array
    iters_left: jax.Array


def init_state(spec: RARHMM, params: dict, key, num_iters) -> EMState:
    """EM state for one run from ``params``; ``key`` seeds the transitions' mini-batches."""
    opt_state = spec.transitions.init_opt(_trans(params), key)
    false = jnp.zeros((), bool)
    # a strongly typed -inf: a weak-typed one would make the state after the first chunk a new
    # input type, and the chunk runner would compile twice per fit
    dtype = jnp.result_type(*jax.tree.leaves(params))
    return EMState(params, params, opt_state, jnp.full((), -jnp.inf, dtype), false, false, false,
                   jnp.asarray(num_iters, jnp.int32))


def _trans(params: dict) -> dict:
    return {k: v for k, v in params.items() if k.startswith("trans")}


def e_step(spec: RARHMM, params: dict, d: Design):
    """Posterior over the discrete chain and the EM objective log p(data | theta) + log p(theta).
    The pairwise marginals come summed over time or per step, as the spec's transitions
    declare (``spec.pairwise``)."""
    log_pi0, log_trans, log_lik = spec.potentials(params, d)
    post = inference.smoother_batch_kernel(
        log_pi0, log_trans, log_lik, d.lengths, sum_pairwise=spec.pairwise == "summed"
    )
    return post, jnp.sum(post.log_marginal) + spec.log_prior(params, d.pooled)


def em_step(spec: RARHMM, d: Design, tol, state: EMState) -> tuple[EMState, jax.Array]:
    """One EM iteration (skipped, returning NaN, once the state is done). ``tol`` may be traced.

    If the current estimate has a non-finite objective, EM stops and falls back to the last
    estimate whose objective was finite (``state.prev``)."""

    def run(s: EMState):
        post, obj = e_step(spec, s.params, d)
        params, opt_state = spec.m_step(s.params, s.opt_state, d, post.smoothed, post.pairwise)
        finite = jnp.isfinite(obj)
        # a rejected gradient M-step leaves the estimate unchanged: a stall, not convergence
        accepted = getattr(s.opt_state, "accepted", True)
        converged = (jnp.abs(obj - s.objective) <= tol * jnp.abs(obj)) & accepted
        pick = lambda a, b: jax.tree.map(lambda x, y: jnp.where(finite, x, y), a, b)  # noqa: E731
        new = EMState(
            params=pick(params, s.prev),
            prev=pick(s.params, s.prev),
            opt_state=pick(opt_state, s.opt_state),
            objective=jnp.where(finite, obj, s.objective),
            done=converged | ~finite | (s.iters_left <= 1),
            converged=converged & finite,
            diverged=~finite,
            iters_left=s.iters_left - 1,
        )
        return new, obj

    def skip(s: EMState):
        return s, jnp.array(jnp.nan, dtype=s.objective.dtype)

    return jax.lax.cond(state.done, skip, run, state)


def check_m_steps(spec: RARHMM) -> None:
    """Refuse a spec whose closed-form M-step would not maximise its own model: a component
    subclass that overrides its prior (``sample``) or likelihood (``log_lik``) but inherits the
    conjugate ``m_step``. (Recurrent transitions take gradient steps on whatever ``sample``
    defines, and a regression block's non-conjugate prior is maximised by gradient steps, so both
    are exempt.) Logs (INFO, logger ``hybrid_ppl``) ``spec.m_steps`` when a regression block
    takes the gradient route."""
    parts = {"initial": spec.initial, "dynamics": spec.dynamics, "transitions": spec.transitions,
             "controls": spec.controls}
    for name, part in parts.items():
        if part is None or getattr(part, "gradient_m_step", False):
            continue
        for method in overrides_below(type(part), "m_step", ("sample", "log_lik")):
            raise ValueError(
                f"{name}: {type(part).__name__} overrides {method}() but inherits the closed-form "
                "m_step(), which maximises only its parent's conjugate model; EM would report an "
                "objective it does not maximise. Override m_step() too, give the block a "
                "non-conjugate prior (a GaussianRegression subclass: gradient M-steps), or fit "
                "with method='map'."
            )
    routes = spec.m_steps
    if any(v.startswith("gradient") for k, v in routes.items() if k != "transitions"):
        logger.info("EM M-steps: %s", "; ".join(f"{k}: {v}" for k, v in routes.items()))


def kmeans_init(spec: RARHMM, d: Design, key, num_iters: int = 25) -> dict:
    """Parameters from k-means on standardised ``[x_{t-1}, u_{t-1}, x_t - x_{t-1}]``, followed by
    one M-step with hard responsibilities (and hard pairwise counts)."""
    K = spec.num_states
    N, T, D = d.obs.shape
    steps = spec.unwrap_onto(d.obs[:, 1:], d.obs[:, :-1]) - d.obs[:, :-1]  # x_t - x_{t-1}
    pts = jnp.concatenate([d.trans_in, steps], -1)  # (N, T-1, P)
    valid = (jnp.arange(1, T)[None, :] < d.lengths[:, None]).reshape(-1)
    flat = pts.reshape(-1, pts.shape[-1])
    w = valid.astype(flat.dtype)
    mu = jnp.sum(flat * w[:, None], 0) / w.sum()
    sd = jnp.sqrt(jnp.sum((flat - mu) ** 2 * w[:, None], 0) / w.sum())
    z = (flat - mu) / jnp.where(sd > 1e-12, sd, 1.0)
    k_init, k_trans = jax.random.split(key)
    # k-means++-free start: K distinct valid points chosen at random
    prob = w / w.sum()
    centers = z[jax.random.choice(k_init, z.shape[0], (K,), replace=False, p=prob)]

    def lloyd(centers, _):
        dist2 = jnp.sum((z[:, None, :] - centers[None]) ** 2, -1)
        onehot = jax.nn.one_hot(jnp.argmin(dist2, -1), K) * w[:, None]
        counts = onehot.sum(0)
        new = (onehot.T @ z) / jnp.where(counts > 0, counts, 1.0)[:, None]
        return jnp.where((counts > 0)[:, None], new, centers), None

    centers, _ = jax.lax.scan(lloyd, centers, None, length=num_iters)
    labels = jnp.argmin(jnp.sum((z[:, None, :] - centers[None]) ** 2, -1), -1).reshape(N, T - 1)
    hard = jax.nn.one_hot(labels, K)  # labels of steps 1..T-1
    hard = jnp.concatenate([hard[:, :1], hard], 1)  # step 0 shares step 1's label
    hard = hard * (jnp.arange(T)[None, :] < d.lengths[:, None])[..., None]
    pairwise = hard[:, :-1, :, None] * hard[:, 1:, None, :]
    template = spec.init_params(k_trans, d.pooled)
    opt_state = spec.transitions.init_opt(_trans(template), k_trans)
    params, _ = spec.m_step(template, opt_state, d, hard, pairwise)
    return params


# Compiled programs are cached per (hashable) spec, so fits of same-shaped data reuse them.
# Arrays carry a leading restart axis R, and with ``many`` a dataset axis S before it.
def _batched(fn, many: bool, runs=(0, None), datasets=(0, 0)):
    """vmap over restarts (``runs``: the in_axes; by default the data, second, is shared), and
    with ``many`` over datasets as well (``datasets``: the in_axes of that outer map)."""
    inner = jax.vmap(fn, in_axes=runs)
    return jax.vmap(inner, in_axes=datasets) if many else inner


@functools.lru_cache(maxsize=64)
def _init_states(spec: RARHMM, many: bool):
    return jax.jit(_batched(lambda p, k, n: init_state(spec, p, k, n), many, (0, 0, None),
                            (0, 0, None)))


@functools.lru_cache(maxsize=64)
def _chunk_runner(spec: RARHMM, chunk: int, many: bool):
    step = _batched(lambda s, d, tol: em_step(spec, d, tol, s), many, (0, None, None),
                    (0, 0, None))

    def run(s, d, tol):
        return jax.lax.scan(lambda c, _: step(c, d, tol), s, None, length=chunk)

    return jax.jit(run)


@functools.lru_cache(maxsize=64)
def _kmeans(spec: RARHMM, many: bool):
    return jax.jit(_batched(lambda k, d: kmeans_init(spec, d, k), many))


def finish(spec: RARHMM, state: EMState, d: Design):
    """``(params, objective, diverged)`` of a finished run: the final estimate and its
    objective, or, where that objective is not finite, the last estimate whose objective was."""
    final = e_step(spec, state.params, d)[1]
    ok = jnp.isfinite(final)
    params = jax.tree.map(lambda new, old: jnp.where(ok, new, old), state.params, state.prev)
    return params, jnp.where(ok, final, state.objective), state.diverged | ~ok


@functools.lru_cache(maxsize=64)
def _finish(spec: RARHMM, many: bool):
    return jax.jit(_batched(lambda s, d: finish(spec, s, d), many))


class EMFit(NamedTuple):
    params: dict  # best restart
    history: np.ndarray  # (iters + 1,) objective of the best restart per E-step, then the final
    objectives: np.ndarray  # (restarts,) final objective of each restart
    converged: bool
    diverged: np.ndarray  # (restarts,)
    seconds: float


def run_em(spec: RARHMM, d: Design, **kwargs) -> EMFit:
    """Run EM from ``restarts`` k-means initialisations (or from ``init_params``); keyword
    arguments as :func:`run_em_many`."""
    return _run(spec, d, many=False, **kwargs)[0]


def run_em_many(spec: RARHMM, d: Design, *, num_iters: int = 100, restarts: int = 1,
                seed: int = 0, tol: float = 1e-7, chunk: int = 10,
                init_params: dict | None = None, progress: bool = True) -> list[EMFit]:
    """EM on S datasets at once: every array of ``d`` has a leading dataset axis (same shapes,
    e.g. the protocol's 24 splits); datasets x restarts run as one compiled program."""
    return _run(spec, d, many=True, num_iters=num_iters, restarts=restarts, seed=seed, tol=tol,
                chunk=chunk, init_params=init_params, progress=progress)


def _run(spec, d, *, many, num_iters=100, restarts=1, seed=0, tol=1e-7, chunk=10,
         init_params=None, progress=True) -> list[EMFit]:
    require_x64()
    S = d.obs.shape[0] if many else 1
    lead = (S, restarts) if many else (restarts,)
    # the same restart keys for every dataset: each fit equals fit_em on its dataset alone
    keys = _restart_keys(seed, restarts, S if many else None)
    if init_params is None:
        params = _kmeans(spec, many)(keys, d)
    else:
        params = jax.tree.map(
            lambda x: jnp.broadcast_to(jnp.asarray(x), lead + jnp.shape(x)), init_params
        )
    state = _init_states(spec, many)(params, _restart_keys(seed + 1, restarts, S if many else None),
                                     num_iters)
    run_chunk = _chunk_runner(spec, int(chunk), many)
    tol = np.float64(tol)
    history = []
    t0 = time.perf_counter()
    bar = tqdm(total=num_iters, desc="EM", disable=not progress, leave=False)
    it = 0
    while it < num_iters:
        state, objs = run_chunk(state, d, tol)  # objs (chunk, *lead)
        objs = np.asarray(objs).reshape(chunk, S, restarts)  # the one host sync per chunk
        history.append(objs)
        n = min(chunk, num_iters - it)
        it += n
        bar.update(n)
        if progress:  # mean over datasets of the best restart (finished fits report NaN)
            best = np.max(np.where(np.isfinite(objs[-1]), objs[-1], -np.inf), -1)
            if np.any(np.isfinite(best)):
                bar.set_postfix(objective=f"{best[np.isfinite(best)].mean():.6g}")
        if bool(np.all(np.asarray(state.done))):
            break
    bar.close()
    history = np.concatenate(history, 0)[:num_iters]  # (iters, S, R)
    seconds = time.perf_counter() - t0

    params, final, diverged = _finish(spec, many)(state, d)
    final = np.asarray(final).reshape(S, restarts)
    diverged = np.asarray(diverged).reshape(S, restarts)
    converged = np.asarray(state.converged).reshape(S, restarts)
    if np.any(np.all(~np.isfinite(final), -1)):
        raise FloatingPointError(
            "EM diverged in every restart (the objective was never finite); check the data "
            "scale or strengthen the priors (e.g. noise_scale)."
        )
    if np.any(diverged):
        warnings.warn(f"EM met a non-finite objective in {int(diverged.sum())} of "
                      f"{diverged.size} runs; they keep their last finite estimate",
                      RuntimeWarning, stacklevel=3)
    flat = jax.tree.map(lambda x: np.asarray(x).reshape((S, restarts) + x.shape[len(lead):]),
                        params)
    fits = []
    for i in range(S):
        score = np.where(np.isfinite(final[i]), final[i], -np.inf)
        best = int(np.argmax(score))
        hist = history[:, i, best]
        fits.append(EMFit(
            params={k: jnp.asarray(v[i, best]) for k, v in flat.items()},
            history=np.append(hist[np.isfinite(hist)], final[i, best]),
            objectives=score,
            converged=bool(converged[i, best]),
            diverged=diverged[i],
            seconds=seconds,
        ))
    return fits


def _restart_keys(seed: int, restarts: int, datasets: int | None):
    """(R,) keys, or (S, R) with the same R keys for every dataset."""
    keys = jax.random.split(jax.random.key(seed), restarts)
    return keys if datasets is None else jnp.stack([keys] * datasets)
