"""EM (MAP) for the rAR-HMM: E-step = forward-backward smoother; M-step = closed-form MAP for
the conjugate blocks and monotone Adam steps for recurrent transitions.

Restarts are vmapped into one compiled program; the loop runs ``chunk`` iterations per compiled
call (``lax.scan``), so the host syncs once per chunk (progress bar, tolerance, divergence),
not once per iteration, and the loop never re-traces.
"""

from __future__ import annotations

import functools
import time
import warnings
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from .. import enable_x64, inference
from ..model import RARHMM, Design


class EMState(NamedTuple):
    params: dict
    opt_state: object
    objective: jax.Array  # objective of the params before the last M-step
    done: jax.Array  # converged, diverged or out of iterations
    diverged: jax.Array
    iters_left: jax.Array


def e_step(spec: RARHMM, params: dict, d: Design):
    """Posterior over the discrete chain and the EM objective log p(data | theta) + log p(theta)."""
    log_pi0, log_trans, log_lik = spec.potentials(params, d)
    post = inference.smoother_batch_kernel(
        log_pi0, log_trans, log_lik, d.lengths, sum_pairwise=True
    )
    return post, jnp.sum(post.log_marginal) + spec.log_prior(params)


def em_step(spec: RARHMM, d: Design, tol: float, state: EMState) -> tuple[EMState, jax.Array]:
    """One EM iteration (skipped, returning NaN, once the state is done)."""

    def run(s: EMState):
        post, obj = e_step(spec, s.params, d)
        params, opt_state = spec.m_step(s.params, s.opt_state, d, post.smoothed, post.pairwise)
        finite = jnp.isfinite(obj)
        converged = jnp.abs(obj - s.objective) <= tol * jnp.abs(obj)
        keep = lambda new, old: jnp.where(finite, new, old)  # noqa: E731
        new = EMState(
            params=jax.tree.map(keep, params, s.params),
            opt_state=jax.tree.map(keep, opt_state, s.opt_state),
            objective=jnp.where(finite, obj, s.objective),
            done=converged | ~finite | (s.iters_left <= 1),
            diverged=~finite,
            iters_left=s.iters_left - 1,
        )
        return new, obj

    def skip(s: EMState):
        return s, jnp.array(jnp.nan, dtype=s.objective.dtype)

    return jax.lax.cond(state.done, skip, run, state)


def kmeans_init(spec: RARHMM, d: Design, key, num_iters: int = 25) -> dict:
    """Parameters from k-means on standardised ``[x_{t-1}, u_{t-1}, x_t - x_{t-1}]``, followed by
    one M-step with hard responsibilities (and hard pairwise counts)."""
    K = spec.num_states
    N, T, D = d.obs.shape
    pts = jnp.concatenate([d.trans_in, d.obs[:, 1:] - d.obs[:, :-1]], -1)  # (N, T-1, P)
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
    template = spec.init_params(k_trans)
    opt_state = spec.transitions.init_opt(
        {k: v for k, v in template.items() if k.startswith("trans")}
    )
    params, _ = spec.m_step(template, opt_state, d, hard, pairwise)
    return params


# Compiled programs are cached per (hashable) spec, so fits of same-shaped data reuse them.
@functools.lru_cache(maxsize=64)
def _chunk_runner(spec: RARHMM, tol: float, chunk: int):
    step = jax.vmap(lambda s, d: em_step(spec, d, tol, s), in_axes=(0, None))
    return jax.jit(lambda s, d: jax.lax.scan(lambda c, _: step(c, d), s, None, length=chunk))


@functools.lru_cache(maxsize=64)
def _kmeans(spec: RARHMM):
    return jax.jit(jax.vmap(lambda k, d: kmeans_init(spec, d, k), in_axes=(0, None)))


@functools.lru_cache(maxsize=64)
def _final_objective(spec: RARHMM):
    return jax.jit(jax.vmap(lambda p, d: e_step(spec, p, d)[1], in_axes=(0, None)))


class EMFit(NamedTuple):
    params: dict  # best restart
    history: np.ndarray  # (iters,) objective of the best restart, one per E-step
    objectives: np.ndarray  # (restarts,) final objective of each restart
    converged: bool
    diverged: np.ndarray  # (restarts,)
    seconds: float


def run_em(spec: RARHMM, d: Design, *, num_iters: int = 100, restarts: int = 1, seed: int = 0,
           tol: float = 1e-7, chunk: int = 10, init_params: dict | None = None,
           progress: bool = True) -> EMFit:
    """Run EM from ``restarts`` k-means initialisations (or from ``init_params``)."""
    enable_x64()
    keys = jax.random.split(jax.random.key(seed), restarts)
    if init_params is None:
        params = _kmeans(spec)(keys, d)
    else:
        params = jax.tree.map(
            lambda x: jnp.broadcast_to(jnp.asarray(x), (restarts,) + jnp.shape(x)), init_params
        )
    opt_state = jax.vmap(lambda p: spec.transitions.init_opt(
        {k: v for k, v in p.items() if k.startswith("trans")}))(params)
    state = EMState(params, opt_state, jnp.full((restarts,), -jnp.inf),
                    jnp.zeros((restarts,), bool), jnp.zeros((restarts,), bool),
                    jnp.full((restarts,), num_iters))
    run_chunk = _chunk_runner(spec, float(tol), int(chunk))
    history = []
    t0 = time.perf_counter()
    bar = tqdm(total=num_iters, desc="EM", disable=not progress, leave=False)
    it = 0
    while it < num_iters:
        state, objs = run_chunk(state, d)  # objs (chunk, R)
        objs = np.asarray(objs)  # the one host sync per chunk
        history.append(objs)
        n = min(chunk, num_iters - it)
        it += n
        bar.update(n)
        best = np.nanmax(objs[-1]) if np.any(np.isfinite(objs[-1])) else np.nan
        bar.set_postfix(objective=f"{best:.6g}")
        if bool(np.all(np.asarray(state.done))):
            break
    bar.close()
    history = np.concatenate(history, 0)[:num_iters]  # (iters, R)

    # objective of the final parameters (after the last M-step)
    final = np.asarray(_final_objective(spec)(state.params, d))
    diverged = np.asarray(state.diverged) | ~np.isfinite(final)
    if np.all(diverged):
        raise FloatingPointError(
            "EM diverged in every restart (the objective became NaN/Inf); check the data scale "
            "or strengthen the priors (e.g. noise_scale)."
        )
    if np.any(diverged):
        warnings.warn(f"EM diverged in {int(diverged.sum())} of {restarts} restarts; they were "
                      "dropped", RuntimeWarning, stacklevel=2)
    score = np.where(diverged, -np.inf, final)
    best = int(np.argmax(score))
    hist = history[:, best]
    hist = np.append(hist[np.isfinite(hist)], final[best])
    return EMFit(
        params=jax.tree.map(lambda x: x[best], state.params),
        history=hist,
        objectives=score,
        converged=bool(np.asarray(state.done)[best] and not diverged[best]),
        diverged=diverged,
        seconds=time.perf_counter() - t0,
    )
