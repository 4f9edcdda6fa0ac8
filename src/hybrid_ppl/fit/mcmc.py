"""Full Bayesian inference on the same NumPyro model: NUTS started from a point estimate.

The discrete chain stays marginalised (the scan filter inside ``spec.model``), so NUTS samples
only the continuous parameters. Label switching is resolved by relabelling: with ``init`` given,
every draw's regimes are matched to the (first) initial estimate's by the Hungarian algorithm on
the dynamics weights and every regime axis of every site is permuted to match
(:mod:`hybrid_ppl.fit.relabel`), so chains started from differently labelled EM restarts, or a
chain that swaps labels, give comparable draws. The sampler's trouble signs (divergences, trees
cut at the maximum depth) are raised as :class:`SamplerWarning`.

The metric (inverse mass matrix) is NumPyro's windowed adaptation by default. ``metric="laplace"``
fixes it instead at the inverse Hessian of the potential energy at the initial estimate (a dense
Laplace approximation in NumPyro's unconstrained space), adapting only the step size. For
well-identified dynamics with small process noise the posterior scales span many orders of
magnitude (posterior sd ~1e-3 for the weights of a low-noise system, ~1-10 for prior-dominated
sites), more than the windowed estimate, regularised towards 1e-3 per variance, resolves.
"""

from __future__ import annotations

import functools
import inspect
import warnings
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree
from numpyro.infer import MCMC, NUTS, init_to_median
from numpyro.infer.util import (
    constrain_fn,
    find_valid_initial_params,
    potential_energy,
    unconstrain_fn,
)

from ..data import is_int, is_real
from ..model import RARHMM
from .relabel import relabel_attrs, relabel_draws
from .result import to_datatree

MAX_DEPTH_FRACTION = 0.1  # warn when more draws than this hit the maximum tree depth


class SamplerWarning(RuntimeWarning):
    """NUTS showed a sign that its draws may not be trustworthy (divergences, trees cut at the
    maximum depth)."""


def fit_nuts(spec: RARHMM, obs, act=None, *, init=None, num_warmup: int = 500,
             num_samples: int = 500, num_chains: int = 1, seed: int = 0, lengths=None,
             relabel: bool | None = None, metric: str = "adapt", progress: bool = True,
             **nuts_kwargs):
    """Run NUTS on ``spec.model`` and return the ArviZ ``DataTree``: ``posterior`` (named dims as
    :meth:`FitResult.to_arviz`), ``sample_stats`` and the per-sequence log likelihood
    ``log_likelihood/trajectory (chain, draw, sequence)`` (for ``az.loo`` over sequences).
    ``sample_stats`` holds what ArviZ's diagnostics read: ``diverging``, ``energy``
    (``az.bfmi``, energy plots), ``tree_depth``, ``n_steps``, ``acceptance_rate``,
    ``step_size``, and after relabelling ``relabel_permutation (chain, draw, state)``.

    Args:
        init: a FitResult (or params dict) whose values start every chain, or a list of them,
            one per chain (e.g. EM restarts; ``num_chains`` is then their number). The spec stays
            the caller's (the structures must agree) and a FitResult's input standardisation is
            kept (a list's must agree). Without it each chain starts from the prior median of
            each site (NumPyro's ``init_to_median``).
        relabel: relabel the draws to the labelling of ``init`` (the first, for a list) with
            :func:`~hybrid_ppl.fit.relabel.relabel_draws`; default True when ``init`` is given.
            Recorded in ``attrs["relabelled"]`` (1/0) and ``attrs["relabel_permuted_fraction"]``.
        metric: ``"adapt"`` (NumPyro's windowed adaptation, diagonal unless ``dense_mass``) or
            ``"laplace"``: dense, fixed at :func:`laplace_inverse_mass` of the potential at the
            (first) ``init``, only the step size adapted; needs ``init``. In ``attrs["metric"]``.
        nuts_kwargs: passed to ``numpyro.infer.NUTS`` (``max_tree_depth``,
            ``target_accept_prob``, ...).

    Warns :class:`SamplerWarning` when any draw diverged or more than 10 % of the draws hit the
    maximum tree depth (of the sampling phase).

    The sampler runs on the potential energy of ``spec.model`` compiled once per spec and data
    shape (``numpyro.infer.util.potential_energy`` under ``jax.jit``), with the data as traced
    arguments: handing NumPyro the model itself made it evaluate the model op by op (to trace
    it, to initialise each chain, to map the draws back), which cost 20-40 s of tiny
    compilations per call on 2 cores before sampling began.
    """
    from . import _check_int, _setup, init_params_of

    for name, value, low in (("num_warmup", num_warmup, 0), ("num_samples", num_samples, 1),
                             ("num_chains", num_chains, 1), ("seed", seed, 0)):
        _check_int(name, value, low)
    if "potential_fn" in nuts_kwargs or "model" in nuts_kwargs:
        raise ValueError("nuts_kwargs: the model is spec.model; pass no model or potential_fn")
    if unknown := sorted(set(nuts_kwargs) - set(inspect.signature(NUTS).parameters)):
        raise ValueError(f"nuts_kwargs: {unknown[0]!r} is not an argument of numpyro.infer.NUTS")
    if "target_accept_prob" in nuts_kwargs:
        p = nuts_kwargs["target_accept_prob"]
        if not (is_real(p) and 0 < p < 1):
            raise ValueError(f"target_accept_prob: expected a number in (0, 1), got {p!r}")
    if "max_tree_depth" in nuts_kwargs:
        depth = nuts_kwargs["max_tree_depth"]
        pair = isinstance(depth, (tuple, list)) and len(depth) == 2
        if not (is_int(depth, 1) or (pair and all(is_int(v, 1) for v in depth))):
            raise ValueError(f"max_tree_depth: expected an integer >= 1 or a pair of them "
                             f"(warm-up, sampling), got {depth!r}")
        nuts_kwargs["max_tree_depth"] = tuple(depth) if pair else depth
    inits = list(init) if isinstance(init, (list, tuple)) else None
    if inits is not None:
        if not inits:
            raise ValueError("init: expected a FitResult, a params dict, a non-empty list of "
                             "them or None, got an empty list")
        if num_chains not in (1, len(inits)):
            raise ValueError(f"num_chains: {num_chains} chains but init lists {len(inits)} "
                             f"starts (one per chain)")
        num_chains, init = len(inits), inits[0]
    if relabel is None:
        relabel = init is not None
    if relabel and init is None:
        raise ValueError("relabel: relabelling needs a reference labelling, pass init=")
    if metric not in ("adapt", "laplace"):
        raise ValueError(f"metric: expected 'adapt' or 'laplace', got {metric!r}")
    if metric == "laplace":
        if init is None:
            raise ValueError("metric: 'laplace' is the curvature at a point estimate, pass init=")
        own = {"dense_mass", "inverse_mass_matrix", "adapt_mass_matrix"}
        clash = sorted(own & set(nuts_kwargs))
        if clash:
            raise ValueError(f"metric: 'laplace' sets {', '.join(clash)} itself; pass one or "
                             "the other")
    d, params = _setup(spec, obs, act, lengths, init)
    prog = _programs(spec)
    key_init, key_run = jax.random.split(jax.random.key(seed))
    if params is None:  # prior medians, one per chain
        start = prog.median_start(jax.random.split(key_init, num_chains), d)
    else:
        starts = [params] * (num_chains if inits is None else 1)
        starts += [_check_same_stats(spec, x, d, init_params_of) for x in (inits or [])[1:]]
        start = jax.tree.map(lambda *v: jnp.stack(v), *[prog.unconstrain(p, d) for p in starts])
    if metric == "laplace":
        nuts_kwargs = dict(nuts_kwargs, dense_mass=True, adapt_mass_matrix=False,
                           inverse_mass_matrix=prog.laplace(jax.tree.map(lambda v: v[0], start), d))
    if num_chains == 1:
        start = jax.tree.map(lambda v: v[0], start)
    kernel = NUTS(potential_fn=lambda u: prog.potential(u, d), **nuts_kwargs)
    mcmc = MCMC(kernel, num_warmup=num_warmup, num_samples=num_samples, num_chains=num_chains,
                chain_method="vectorized", progress_bar=progress)
    mcmc.run(key_run, init_params=start,
             extra_fields=("diverging", "energy", "num_steps", "accept_prob",
                           "adapt_state.step_size"))
    draws = prog.constrain(mcmc.get_samples(group_by_chain=True), d)
    draws = {k: np.asarray(v) for k, v in draws.items()}
    extra = {k: np.asarray(v) for k, v in mcmc.get_extra_fields(group_by_chain=True).items()}
    n_steps = extra["num_steps"]
    stats = {"diverging": extra["diverging"], "energy": extra["energy"], "n_steps": n_steps,
             "tree_depth": np.floor(np.log2(np.maximum(n_steps, 1))).astype(int) + 1,
             "acceptance_rate": extra["accept_prob"],
             "step_size": extra["adapt_state.step_size"]}
    max_depth = nuts_kwargs.get("max_tree_depth", 10)
    max_depth = int(max_depth[1] if isinstance(max_depth, tuple) else max_depth)
    for message in sampler_warnings(stats, max_depth):
        warnings.warn(message, SamplerWarning, stacklevel=2)
    attrs = {"relabelled": 0, "max_tree_depth": max_depth, "metric": metric}
    if relabel:
        draws, perms = relabel_draws(draws, params)
        stats["relabel_permutation"] = perms
        attrs.update(relabel_attrs(perms))
    log_lik = prog.log_lik(draws, d)
    tree = to_datatree(spec, draws, {"sample_stats": stats,
                                     "log_likelihood": {"trajectory": np.asarray(log_lik)}})
    tree.attrs.update(attrs)
    return tree


class _Programs(NamedTuple):
    unconstrain: object  # (params, design) -> unconstrained params
    potential: object  # (unconstrained, design) -> -log p(theta, data) in unconstrained space
    constrain: object  # ({site: (chain, draw, ...)} unconstrained, design) -> params
    median_start: object  # (keys (C,), design) -> unconstrained prior medians (C, ...)
    log_lik: object  # ({site: (chain, draw, ...)}, design) -> (chain, draw, N)
    laplace: object  # (unconstrained, design) -> dense inverse mass matrix (P, P)


@functools.lru_cache(maxsize=16)
def _programs(spec: RARHMM) -> _Programs:
    """The compiled pieces of a NUTS run on ``spec.model``, data as traced arguments, cached per
    spec (a new run on data of a seen shape recompiles only the sampler loop)."""

    def args(d):
        return (d.obs, d.act, d.lengths, d.input_stats)

    def median(key, d):
        shapes = unconstrain_fn(spec.model, args(d), {}, spec.init_params(key, d.pooled))
        (u, _, _), _ = find_valid_initial_params(key, spec.model, init_strategy=init_to_median,
                                                 model_args=args(d), prototype_params=shapes)
        return u

    per_draw = lambda f: jax.vmap(jax.vmap(f, (0, None)), (0, None))  # noqa: E731
    return _Programs(
        unconstrain=jax.jit(lambda p, d: unconstrain_fn(spec.model, args(d), {}, p)),
        potential=jax.jit(lambda u, d: potential_energy(spec.model, args(d), {}, u)),
        constrain=jax.jit(per_draw(lambda u, d: constrain_fn(spec.model, args(d), {}, u))),
        median_start=jax.jit(jax.vmap(median, (0, None))),
        log_lik=jax.jit(per_draw(spec.log_joint)),
        laplace=jax.jit(lambda u, d: laplace_inverse_mass(
            lambda v: potential_energy(spec.model, args(d), {}, v), u)),
    )


def laplace_inverse_mass(potential, u: dict, floor: float = 1e-8) -> jax.Array:
    """``(P, P)``: the inverse Hessian of ``potential`` (a function of a dict of unconstrained
    sites) at ``u``, over the sites flattened as NumPyro flattens them (``ravel_pytree``), with
    its eigenvalues floored at ``floor`` times the largest so that it is positive definite where
    ``u`` is not exactly a mode or a direction is flat."""
    flat, unravel = ravel_pytree(u)
    H = jax.hessian(lambda f: potential(unravel(f)))(flat)
    lam, V = jnp.linalg.eigh((H + H.T) / 2)
    return (V / jnp.maximum(lam, floor * lam.max())) @ V.T


def sampler_warnings(stats: dict, max_tree_depth: int,
                     max_depth_fraction: float = MAX_DEPTH_FRACTION) -> list[str]:
    """Messages for NUTS ``stats`` (``diverging``, ``tree_depth``: ``(chain, draw)``): one if
    any draw diverged, one if more than ``max_depth_fraction`` of the draws reached
    ``max_tree_depth``. Empty when neither happened."""
    out = []
    diverging = np.asarray(stats["diverging"], bool)
    total = diverging.size
    if diverging.any():
        out.append(f"NUTS: {int(diverging.sum())} of {total} draws diverged: the sampler met "
                   "curvature its step size cannot follow and the draws may be biased; raise "
                   "target_accept_prob (smaller steps) or reparameterise")
    at_max = np.asarray(stats["tree_depth"]) >= max_tree_depth
    if at_max.mean() > max_depth_fraction:
        out.append(f"NUTS: {int(at_max.sum())} of {total} draws ({at_max.mean():.0%}) hit the "
                   f"maximum tree depth {max_tree_depth}: their trajectories were cut before "
                   "turning back, so the chain explores slowly; raise max_tree_depth or run a "
                   "longer warm-up")
    return out


def _check_same_stats(spec, init, d, init_params_of):
    """The params of one more chain's start, whose input standardisation must be the first's."""
    params, stats = init_params_of(spec, init)
    if stats is not None and not all(np.allclose(a, b) for a, b in zip(stats, d.input_stats,
                                                                       strict=True)):
        raise ValueError("init: the starts' input standardisations differ (fit them to the "
                         "same data)")
    return params


__all__ = ["MAX_DEPTH_FRACTION", "SamplerWarning", "fit_nuts", "laplace_inverse_mass",
           "sampler_warnings"]
