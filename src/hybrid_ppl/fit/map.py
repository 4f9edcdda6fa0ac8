"""MAP by direct optimisation of the NumPyro log density (the second route, for priors without a
closed-form update). Sites are mapped to unconstrained space with ``biject_to(site.support)``;
the objective is the log density of the *constrained* values (no Jacobian), i.e. a true MAP."""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np
from numpyro import handlers
from numpyro.distributions.transforms import biject_to
from numpyro.infer.util import log_density
from tqdm import tqdm

from ..model import RARHMM, Design
from ..optim import lbfgs_step


def site_transforms(spec: RARHMM, params: dict) -> dict:
    """``{site: transform}`` from unconstrained reals to each sample site's support."""
    tr = handlers.trace(handlers.substitute(spec.sample_params, data=params)).get_trace(
        spec.unit_pooled())
    return {k: biject_to(s["fn"].support) for k, s in tr.items() if s["type"] == "sample"}


def run_map(spec: RARHMM, d: Design, init_params: dict, *, num_steps: int = 500,
            chunk: int = 50, progress: bool = True):
    """L-BFGS (optax, zoom line search) on ``-log p(data, theta)``.

    Returns ``(params, history (steps,), seconds)``.
    """
    transforms = site_transforms(spec, init_params)
    args = (d.obs, d.act, d.lengths, d.input_stats)

    def constrain(u):
        return {k: transforms[k](v) for k, v in u.items()}

    def loss(u):
        return -log_density(spec.model, args, {}, constrain(u))[0]

    u = {k: transforms[k].inv(v) for k, v in init_params.items() if k in transforms}
    opt, step = lbfgs_step(loss)
    run_chunk = jax.jit(lambda c: jax.lax.scan(step, c, None, length=chunk))
    carry = (u, opt.init(u))
    history = []
    t0 = time.perf_counter()
    for _ in tqdm(range(-(-num_steps // chunk)), desc="MAP", disable=not progress, leave=False):
        carry, values = run_chunk(carry)
        history.append(np.asarray(values))
    params = constrain(carry[0])
    final = float(-jax.jit(loss)(carry[0]))
    history = np.append(np.concatenate(history)[:num_steps], final)
    if not np.isfinite(final):
        raise FloatingPointError("MAP diverged: the log density became NaN/Inf")
    return {k: jnp.asarray(v) for k, v in params.items()}, history, time.perf_counter() - t0
