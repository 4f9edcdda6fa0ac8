"""Label switching: relabel posterior draws of the regimes to a reference labelling.

The model is invariant under any permutation of the K regimes applied to every regime-indexed
site at once, so its posterior has K! symmetric copies of each mode. Chains started in
different copies (e.g. from different EM restarts), or a chain that crosses between them,
average unrelated regimes. :func:`relabel_draws` matches each draw's regimes to a reference
(an EM / MAP fit) by the Hungarian algorithm on the squared distance between the dynamics
weights, then applies the match to every regime axis of every site: the axes
:func:`~hybrid_ppl.fit.result.to_datatree` names ``state`` or ``state_to``
(:func:`~hybrid_ppl.fit.result.regime_axes`). Those are the per-regime dynamics, noise, controls
and initial-state sites, both axes of the transition matrix ``trans_probs`` / logits
``trans_logits``, and the destination axis of the recurrent link (``trans_weights`` rows, the
neural link's output layer ``trans_net/out.kernel`` columns and ``trans_net/out.bias``).

The match is only as good as the regimes are distinct: where two regimes have nearly the same
dynamics weights their labels are not identified and a draw's match between them is arbitrary
(``attrs["relabel_permuted_fraction"]`` of a single chain far above 0 is the sign); pass
``sites=`` to match on more (e.g. ``("dyn_weights", "dyn_cov")``).

Convention: a permutation ``perm (K,)`` maps new labels to old ones, ``new[..., i, ...] =
old[..., perm[i], ...]`` on every regime axis.
"""

from __future__ import annotations

import json
from collections.abc import Mapping

import numpy as np
from scipy.optimize import linear_sum_assignment

from .result import FitResult, regime_axes

MATCH_SITES = ("dyn_weights",)


def permute_params(params: Mapping, perm) -> dict:
    """One labelling's parameters ``{site: array}`` (no chain/draw axes) with the regimes
    reordered: ``new[i] = old[perm[i]]`` on every regime axis. ``perm``: a permutation of
    ``range(K)``. Returns numpy arrays."""
    params = _check_params("params", params, lead=0)
    K = _num_states("params", params)
    perm = np.asarray(perm)
    if perm.shape != (K,) or not np.array_equal(np.sort(perm), np.arange(K)):
        raise ValueError(f"perm: expected a permutation of range({K}), got {perm.tolist()}")
    return {k: _permute(v, regime_axes(k, v.ndim), perm, 0) for k, v in params.items()}


def matching_cost(draws: Mapping, reference, sites=MATCH_SITES) -> np.ndarray:
    """``(chain, draw, K, K)``: ``cost[c, s, i, j]`` = squared distance between the reference's
    regime i and draw (c, s)'s regime j, summed over ``sites`` (default: the dynamics weights
    ``dyn_weights (K, D, F)``)."""
    ref = _reference(reference)
    draws = _check_params("draws", draws, lead=2)
    cost = 0.0
    for site in sites:
        if site not in draws or site not in ref:
            raise ValueError(f"sites: {site!r} must be a site of both the draws and the "
                             f"reference (draws have {sorted(draws)})")
        a, r = draws[site], ref[site]
        if a.shape[2:] != r.shape:
            raise ValueError(f"draws: site {site!r} has shape {a.shape[2:]} per draw, the "
                             f"reference {r.shape}")
        a = a.reshape(a.shape[:3] + (-1,))  # (C, S, K, P)
        r = r.reshape(r.shape[0], -1)  # (K, P)
        cost = cost + np.sum((r[None, None, :, None] - a[:, :, None]) ** 2, -1)
    return np.asarray(cost)


def relabel_draws(draws: Mapping, reference, sites=MATCH_SITES) -> tuple[dict, np.ndarray]:
    """Relabel posterior draws to the labelling of ``reference``.

    Args:
        draws: ``{site: (chain, draw, ...)}`` (what ``MCMC.get_samples(group_by_chain=True)``
            returns; NumPyro site names).
        reference: a :class:`FitResult` or its params dict (same spec).
        sites: sites whose per-regime values are matched (squared distance, summed).

    Returns:
        ``(relabelled draws {site: (chain, draw, ...)}, perms (chain, draw, K))`` with
        ``relabelled[c, s][..., i] = draws[c, s][..., perms[c, s, i]]`` on every regime axis.
    """
    draws = _check_params("draws", draws, lead=2)
    cost = matching_cost(draws, reference, sites)
    C, S, K, _ = cost.shape
    perms = np.empty((C, S, K), dtype=np.int64)
    for c in range(C):
        for s in range(S):
            perms[c, s] = linear_sum_assignment(cost[c, s])[1]
    return {k: _permute(v, regime_axes(k, v.ndim - 2), perms, 2)
            for k, v in draws.items()}, perms


def relabel_posterior(tree, reference, sites=MATCH_SITES):
    """:func:`relabel_draws` on the ``posterior`` group of an ArviZ ``DataTree`` made by
    :func:`~hybrid_ppl.fit.fit_nuts` or :meth:`FitResult.to_arviz`. Returns a relabelled copy
    (the log likelihood and sample stats are unchanged: they are label-invariant) with
    ``attrs["relabelled"] = 1`` and ``attrs["relabel_permuted_fraction"]``."""
    if not hasattr(tree, "attrs") or "sites" not in tree.attrs or "posterior" not in tree:
        raise ValueError("tree: expected a DataTree from fit_nuts or FitResult.to_arviz (with "
                         "a posterior group and attrs['sites'])")
    names = json.loads(tree.attrs["sites"])  # DataTree variable -> site
    post = tree["posterior"]
    draws = {site: np.asarray(post[var].values) for var, site in names.items()}
    new, perms = relabel_draws(draws, reference, sites)
    out = tree.copy(deep=True)
    for var, site in names.items():
        out["posterior"][var].values[...] = new[site]
    out.attrs.update(relabel_attrs(perms))
    return out


def relabel_attrs(perms) -> dict:
    """DataTree attrs recording a relabelling: ``relabelled = 1`` and the fraction of draws
    whose permutation is not the identity."""
    perms = np.asarray(perms)
    moved = np.any(perms != np.arange(perms.shape[-1]), -1)
    return {"relabelled": 1, "relabel_permuted_fraction": float(np.mean(moved))}


# ---- helpers -----------------------------------------------------------------------------------
def _permute(v, axes, perm, lead: int):
    """Reorder ``v``'s regime ``axes`` (counted after ``lead`` leading axes) by ``perm``
    (``lead`` leading axes + (K,), broadcast over the rest)."""
    for a in axes:
        ax = lead + a
        shape = perm.shape[:-1] + (1,) * a + (perm.shape[-1],) + (1,) * (v.ndim - ax - 1)
        v = np.take_along_axis(v, perm.reshape(shape), axis=ax)
    return v


def _check_params(name: str, params, lead: int) -> dict:
    if not isinstance(params, Mapping) or not params:
        raise ValueError(f"{name}: expected a non-empty dict of site -> array, got "
                         f"{type(params).__name__}")
    out = {k: np.asarray(v) for k, v in params.items()}
    if lead:
        leads = {v.shape[:lead] for v in out.values()}
        if len(leads) != 1 or any(v.ndim < lead for v in out.values()):
            raise ValueError(f"{name}: every site needs the same leading (chain, draw) axes, "
                             f"got {sorted(str(s) for s in leads)}")
    K = _num_states(name, out, lead)
    for k, v in out.items():
        for a in regime_axes(k, v.ndim - lead):
            if v.shape[lead + a] != K:
                raise ValueError(f"{name}: site {k!r} has {v.shape[lead + a]} entries on a "
                                 f"regime axis, dyn_weights has {K} regimes")
    return out


def _num_states(name: str, params: dict, lead: int = 0) -> int:
    if "dyn_weights" not in params:
        raise ValueError(f"{name}: no 'dyn_weights' site (got {sorted(params)})")
    return int(params["dyn_weights"].shape[lead])


def _reference(reference) -> dict:
    if isinstance(reference, FitResult):
        reference = reference.params
    return _check_params("reference", reference, lead=0)


__all__ = ["MATCH_SITES", "matching_cost", "permute_params", "relabel_attrs", "relabel_draws",
           "relabel_posterior"]
