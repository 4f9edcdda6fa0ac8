"""Full Bayesian inference on the same NumPyro model: NUTS started from a point estimate.

The discrete chain stays marginalised (the scan filter inside ``spec.model``), so NUTS samples
only the continuous parameters. Label switching is not resolved here: start from an EM fit and
keep warm-up short enough that chains stay in one mode, or relabel the draws afterwards.
"""

from __future__ import annotations

import jax
import numpy as np
from numpyro.infer import MCMC, NUTS, init_to_median, init_to_value

from ..model import RARHMM
from .result import FitResult, to_datatree


def fit_nuts(spec: RARHMM, obs, act=None, *, init: FitResult | None = None,
             num_warmup: int = 500, num_samples: int = 500, num_chains: int = 1, seed: int = 0,
             lengths=None, progress: bool = True, **nuts_kwargs):
    """Run NUTS on ``spec.model`` and return the ArviZ ``DataTree``: ``posterior`` (named dims as
    :meth:`FitResult.to_arviz`), ``sample_stats`` and the per-sequence log likelihood
    ``log_likelihood/trajectory (chain, draw, sequence)`` (for ``az.loo`` / ``az.waic`` over
    sequences). ``sample_stats`` holds what ArviZ's diagnostics read: ``diverging``, ``energy``
    (``az.bfmi``, energy plots), ``tree_depth``, ``n_steps``, ``acceptance_rate``,
    ``step_size``.

    ``init``: a FitResult (or params dict) whose values start every chain; the spec stays the
    caller's (the structures must agree) and a FitResult's input standardisation is kept.
    Without it NUTS starts from the prior median of each site.
    """
    from . import _setup

    d, params = _setup(spec, obs, act, lengths, init)
    strategy = init_to_median if params is None else init_to_value(values=dict(params))
    kernel = NUTS(spec.model, init_strategy=strategy, **nuts_kwargs)
    mcmc = MCMC(kernel, num_warmup=num_warmup, num_samples=num_samples, num_chains=num_chains,
                chain_method="vectorized", progress_bar=progress)
    mcmc.run(jax.random.key(seed), d.obs, d.act, d.lengths, d.input_stats,
             extra_fields=("diverging", "energy", "num_steps", "accept_prob",
                           "adapt_state.step_size"))
    draws = mcmc.get_samples(group_by_chain=True)
    extra = {k: np.asarray(v) for k, v in mcmc.get_extra_fields(group_by_chain=True).items()}
    n_steps = extra["num_steps"]
    stats = {"diverging": extra["diverging"], "energy": extra["energy"], "n_steps": n_steps,
             "tree_depth": np.floor(np.log2(np.maximum(n_steps, 1))).astype(int) + 1,
             "acceptance_rate": extra["accept_prob"],
             "step_size": extra["adapt_state.step_size"]}
    log_lik = jax.jit(jax.vmap(jax.vmap(lambda p: spec.log_joint(p, d))))(draws)
    return to_datatree(spec, draws, {"sample_stats": stats,
                                     "log_likelihood": {"trajectory": np.asarray(log_lik)}})


__all__ = ["fit_nuts"]
