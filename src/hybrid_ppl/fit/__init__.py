"""Fitters. All of them take a spec and data and return a :class:`FitResult`."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from ..components.regression import check_ridge
from ..config import require_x64
from ..data import Standardization, is_int, is_real
from ..model import RARHMM, compiled_design
from .em import _kmeans, check_m_steps, kmeans_init, run_em, run_em_many
from .ensemble import Ensemble, fit_ensemble
from .map import run_map
from .mcmc import SamplerWarning, fit_nuts
from .relabel import permute_params, relabel_draws, relabel_posterior
from .result import FitResult


def _check_int(name: str, value, low: int) -> int:
    if not is_int(value, low):
        raise ValueError(f"{name}: expected an integer >= {low}, got {value!r}")
    return int(value)


def _check_budget(num_iters, restarts, seed, tol, chunk):
    _check_int("num_iters", num_iters, 1)
    _check_int("restarts", restarts, 1)
    _check_int("seed", seed, 0)
    _check_int("chunk", chunk, 1)
    if not (is_real(tol) and tol >= 0):
        raise ValueError(f"tol: expected a finite number >= 0, got {tol!r}")


def init_params_of(spec: RARHMM, init) -> tuple[dict | None, Standardization | None]:
    """``(params, input_stats)`` from ``init`` (a FitResult, a params dict or None), checked
    against the structure of ``spec``: the caller's spec is kept (its priors and settings), the
    init only brings values (and, from a FitResult, the input standardisation they belong to)."""
    if init is None:
        return None, None
    stats = None
    if isinstance(init, FitResult):
        init, stats = init.params, init.input_stats
    if not isinstance(init, dict):
        raise ValueError(f"init: expected a FitResult, a params dict or None, got "
                         f"{type(init).__name__}")
    want = jax.eval_shape(spec.init_params, jax.random.key(0))
    got = {k: tuple(np.shape(v)) for k, v in init.items()}
    want = {k: tuple(v.shape) for k, v in want.items()}
    if got != want:
        diff = sorted(set(got.items()) ^ set(want.items()))
        raise ValueError(f"init: its parameters do not fit this spec's structure (differing "
                         f"sites and shapes: {diff[:6]})")
    return {k: jnp.asarray(v, float) for k, v in init.items()}, stats


def _check_ridge(spec: RARHMM, d) -> None:
    """:func:`~hybrid_ppl.components.regression.check_ridge` of the dynamics prior."""
    prior = getattr(spec.dynamics, "prior", None)
    if prior is not None:
        check_ridge(prior, d.pooled, int(np.sum(np.asarray(d.dyn_mask))))


def _check_varies(batch, name: str = "obs") -> None:
    """A fit needs every observed coordinate to vary: a constant one has zero noise, and every
    regime's noise covariance would collapse onto it."""
    valid = np.asarray(batch.valid)
    x = np.asarray(batch.obs)[valid]  # (steps, D)
    const = np.flatnonzero(np.ptp(x, axis=0) == 0)
    if const.size:
        raise ValueError(f"{name}: columns {const.tolist()} are constant over the data; a fit "
                         "needs every observed coordinate to vary (drop them)")


def _setup(spec: RARHMM, obs, act, lengths, init):
    """``(design, init params)`` for a fit of ``spec`` to data (the design carries the input
    standardisation: the data's own, or an init FitResult's)."""
    require_x64()
    params, stats = init_params_of(spec, init)
    batch = spec.batch(obs, act, lengths)
    _check_varies(batch)
    transitions = int(np.sum(np.asarray(batch.lengths) - 1))
    if params is None and spec.num_states > transitions:
        raise ValueError(f"num_states: {spec.num_states} regimes but the data hold only "
                         f"{transitions} transitions")
    d = compiled_design(spec)(batch, stats)
    _check_ridge(spec, d)
    return d, params


def fit_em(spec: RARHMM, obs, act=None, *, num_iters: int = 100, restarts: int = 1,
           seed: int = 0, tol: float = 1e-7, init=None, lengths=None, chunk: int = 10,
           progress: bool = True) -> FitResult:
    """EM to a MAP estimate.

    Args:
        obs, act: sequences (see :func:`hybrid_ppl.data.as_batch`).
        num_iters: maximum EM iterations; tol: stop when the relative change of the objective
            falls below it.
        restarts: k-means initialisations run in parallel (vmapped); the best is kept.
        init: a FitResult or params dict to start from instead. The spec stays the caller's
            (priors, settings); the structures must agree. A FitResult also brings the input
            standardisation its transition parameters were learned with.
    """
    _check_budget(num_iters, restarts, seed, tol, chunk)
    check_m_steps(spec)
    d, init_params = _setup(spec, obs, act, lengths, init)
    r = run_em(spec, d, num_iters=num_iters, restarts=restarts, seed=seed, tol=tol, chunk=chunk,
               init_params=init_params, progress=progress)
    return FitResult(spec=spec, params=r.params, history=r.history, method="em",
                     converged=r.converged, seconds=r.seconds, objectives=r.objectives,
                     input_stats=d.input_stats)


def fit_em_many(spec: RARHMM, datasets, *, num_iters: int = 100, restarts: int = 1,
                seed: int = 0, tol: float = 1e-7, chunk: int = 10,
                progress: bool = True) -> list[FitResult]:
    """EM on several same-shaped datasets as one compiled program (datasets x restarts vmapped),
    e.g. the protocol's 24 splits. ``datasets``: a list of ``(obs, act)`` pairs (``act`` None
    for a model without inputs) or of Datasets. Each fit is the one :func:`fit_em` would give on
    its dataset alone (own input standardisation, same seeds); a new set of datasets of the same
    shapes reuses the compiled program."""
    require_x64()
    _check_budget(num_iters, restarts, seed, tol, chunk)
    check_m_steps(spec)
    if not isinstance(datasets, (list, tuple)) or not datasets:
        raise ValueError("datasets: expected a non-empty list of (obs, act) pairs or Datasets")
    pairs = [(x, None) if hasattr(x, "obs") else tuple(x) for x in datasets]
    if any(len(p) != 2 for p in pairs):
        raise ValueError("datasets: expected (obs, act) pairs or Datasets, got a tuple of "
                         f"{sorted({len(p) for p in pairs} - {2})} elements")
    batches = [spec.batch(o, a) for o, a in pairs]
    for i, b in enumerate(batches):
        _check_varies(b, f"datasets[{i}]")
    shapes = {(b.obs.shape, b.act.shape) for b in batches}
    if len(shapes) != 1:
        raise ValueError(f"datasets: all datasets must have the same shapes, got {sorted(shapes)}")
    design = compiled_design(spec)
    designs = [design(b) for b in batches]
    for one in designs:
        _check_ridge(spec, one)
    d = jax.tree.map(lambda *x: np.stack(x), *designs)  # host-side
    runs = run_em_many(spec, d, num_iters=num_iters, restarts=restarts, seed=seed, tol=tol,
                       chunk=chunk, progress=progress)
    return [FitResult(spec=spec, params=r.params, history=r.history, method="em",
                      converged=r.converged, seconds=r.seconds, objectives=r.objectives,
                      input_stats=Standardization(*(np.asarray(x[i]) for x in d.input_stats)))
            for i, r in enumerate(runs)]


def fit_map(spec: RARHMM, obs, act=None, *, num_steps: int = 500, seed: int = 0, init=None,
            lengths=None, progress: bool = True) -> FitResult:
    """MAP by L-BFGS on the NumPyro log density, from k-means (or ``init``, as in
    :func:`fit_em`)."""
    _check_int("num_steps", num_steps, 1)
    _check_int("seed", seed, 0)
    d, params = _setup(spec, obs, act, lengths, init)
    if params is None:
        params = jax.tree.map(lambda x: x[0], _kmeans(spec, False)(
            jax.random.split(jax.random.key(seed), 1), d))
    params, history, seconds = run_map(spec, d, params, num_steps=num_steps, progress=progress)
    return FitResult(spec=spec, params=params, history=history, method="map", seconds=seconds,
                     input_stats=d.input_stats)


__all__ = ["Ensemble", "FitResult", "SamplerWarning", "fit_em", "fit_em_many", "fit_ensemble",
           "fit_map", "fit_nuts",
           "init_params_of", "kmeans_init", "permute_params", "relabel_draws",
           "relabel_posterior", "run_em", "run_em_many", "run_map"]
