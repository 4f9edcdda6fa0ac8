"""Fitters. All of them take a spec and data and return a :class:`FitResult`."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from .. import enable_x64
from ..data import Batch
from ..model import RARHMM
from .em import _kmeans, kmeans_init, run_em, run_em_many
from .map import run_map
from .mcmc import fit_nuts
from .result import FitResult


def _setup(spec: RARHMM, obs, act, lengths, init):
    """``(spec, design, init params)``. A FitResult ``init`` brings its own (standardised) spec;
    otherwise recurrent transitions are standardised on this data (a no-op if already set)."""
    enable_x64()
    if isinstance(init, FitResult):
        spec, init = init.spec, init.params
    batch = spec.batch(obs, act, lengths)
    spec = spec.standardized(batch)
    return spec, spec.design(batch), init


def fit_em(spec: RARHMM, obs, act=None, *, num_iters: int = 100, restarts: int = 1,
           seed: int = 0, tol: float = 1e-7, init=None, lengths=None, chunk: int = 10,
           progress: bool = True) -> FitResult:
    """EM to a MAP estimate.

    Args:
        obs, act: sequences (see :func:`hybrid_ppl.data.as_batch`).
        num_iters: maximum EM iterations; tol: stop when the relative change of the objective
            falls below it.
        restarts: k-means initialisations run in parallel (vmapped); the best is kept.
        init: a FitResult or params dict to start from instead (its standardisation is kept).
    """
    if not (num_iters >= 1 and restarts >= 1):
        raise ValueError(f"num_iters/restarts: expected >= 1, got {num_iters}, {restarts}")
    spec, d, init_params = _setup(spec, obs, act, lengths, init)
    r = run_em(spec, d, num_iters=num_iters, restarts=restarts, seed=seed, tol=tol, chunk=chunk,
               init_params=init_params, progress=progress)
    return FitResult(spec=spec, params=r.params, history=r.history, method="em",
                     converged=r.converged, seconds=r.seconds, objectives=r.objectives)


def fit_em_many(spec: RARHMM, datasets, *, num_iters: int = 100, restarts: int = 1,
                seed: int = 0, tol: float = 1e-7, chunk: int = 10,
                progress: bool = True) -> list[FitResult]:
    """EM on several same-shaped datasets as one compiled program (datasets x restarts vmapped),
    e.g. the protocol's 24 splits. ``datasets``: a list of ``(obs, act)`` pairs (``act`` None
    for a model without inputs). The input standardisation of recurrent transitions is taken from
    all datasets pooled (or kept, if the spec already has one), so every fit shares one spec."""
    enable_x64()
    batches = [spec.batch(o, a) for o, a in datasets]
    shapes = {(b.obs.shape, b.act.shape) for b in batches}
    if len(shapes) != 1:
        raise ValueError(f"datasets: all datasets must have the same shapes, got {sorted(shapes)}")
    pooled = Batch(*(jnp.concatenate(x, 0) for x in zip(*batches, strict=True)))
    spec = spec.standardized(pooled)
    d = jax.tree.map(lambda *x: jnp.stack(x), *[spec.design(b) for b in batches])
    runs = run_em_many(spec, d, num_iters=num_iters, restarts=restarts, seed=seed, tol=tol,
                       chunk=chunk, progress=progress)
    return [FitResult(spec=spec, params=r.params, history=r.history, method="em",
                      converged=r.converged, seconds=r.seconds, objectives=r.objectives)
            for r in runs]


def fit_map(spec: RARHMM, obs, act=None, *, num_steps: int = 500, seed: int = 0, init=None,
            lengths=None, progress: bool = True) -> FitResult:
    """MAP by L-BFGS on the NumPyro log density, from k-means (or ``init``)."""
    spec, d, params = _setup(spec, obs, act, lengths, init)
    if params is None:
        params = jax.tree.map(lambda x: x[0], _kmeans(spec, False)(
            jax.random.split(jax.random.key(seed), 1), d))
    params, history, seconds = run_map(spec, d, params, num_steps=num_steps, progress=progress)
    return FitResult(spec=spec, params=params, history=history, method="map", seconds=seconds)


__all__ = ["FitResult", "fit_em", "fit_em_many", "fit_map", "fit_nuts", "kmeans_init", "run_em",
           "run_em_many", "run_map"]
