"""Recurrent transitions whose input dependence depends on the *source* regime (``ssm``'s
"recurrent" transitions with a weight matrix per source state):

    logits_ij(t) = R_ij + W_ij . phi(v_t),   p(z_t = j | z_{t-1} = i, v_t) = softmax_j logits_i.(t)

with ``v_t`` the standardised ``[x_{t-1}, u_{t-1}]`` (as :func:`~hybrid_ppl.components.Linear`
uses; the statistics are data) and ``phi`` the identity (``degree=1``) or all monomials up to
``degree``. Sites ``trans_logits (K, K)`` ~ Normal(0, logit_scale) and ``trans_source_weights
(K, K, P)`` (source, destination, feature) ~ :meth:`SourceRecurrent.weight_prior`.

Row i's weights ``W_i. (K, P)`` move the probabilities out of regime i only, so the regimes can
switch on different parts of the state space depending on where they come from -- which the
destination-only link of :class:`~hybrid_ppl.components.Recurrent` cannot express. (A term
``w_i . v`` that is one vector per source would cancel in the softmax over j.)

Its expected log transition ``sum_t sum_ij xi_t(i, j) log softmax_j(logits_i.(t))`` does not
reduce to counts summed over time, so it declares ``pairwise = "per_step"`` and EM hands it the
per-step pairwise marginals. The M-step is L-BFGS (optax) on that expected log transition plus
the log prior (concave in (R, W) for the default Normal priors), started from the current
estimate and kept only if it does not lower the objective, so EM stays monotone.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpyro
import numpyro.distributions as dist
from numpyro.infer.util import log_density

from ..data import is_int, is_real
from ..optim import lbfgs_step
from .base import TransitionStats, register_site_dims
from .features import monomials, num_monomials

register_site_dims({"trans_source_weights": ("state", "state_to", "trans_feature")})


class SourceOptState(NamedTuple):
    """``accepted``: whether the last M-step's L-BFGS steps were kept (EM does not call a
    rejected, hence unchanged, estimate converged)."""

    accepted: jax.Array


@dataclass(frozen=True)
class SourceRecurrent:
    """Source-dependent recurrent transitions ``logits_ij = R_ij + W_ij . phi(v)``.

    Args:
        degree: features of the standardised ``[x, u]``: 1 = linear, >1 all monomials up to it.
        logit_scale, weight_scale: prior std of R and of W (Normal priors; override
            :meth:`weight_prior` for another prior of W).
        num_steps: L-BFGS iterations per M-step.
    """

    degree: int = 1
    logit_scale: float = 10.0
    weight_scale: float = 1.0
    num_steps: int = 10

    stationary = False
    gradient_m_step = True  # the M-step climbs whatever prior sample() defines
    pairwise = "per_step"  # the M-step needs xi_t(i, j) at every step
    m_step_route = "gradient (L-BFGS)"

    def __post_init__(self):
        for name in ("degree", "num_steps"):
            if not is_int(getattr(self, name), 1):
                raise ValueError(f"{name}: expected an integer >= 1, got {getattr(self, name)!r}")
        for name in ("logit_scale", "weight_scale"):
            if not (is_real(getattr(self, name)) and getattr(self, name) > 0):
                raise ValueError(f"{name}: expected a positive finite number, got "
                                 f"{getattr(self, name)!r}")

    def _features(self, v):
        return v if self.degree == 1 else monomials(v, self.degree)

    def _num_features(self, in_dim: int) -> int:
        return in_dim if self.degree == 1 else num_monomials(in_dim, self.degree)

    # ---- NumPyro sites ----------------------------------------------------------------------
    def weight_prior(self):
        """The prior of every entry of W (batch shape ()): ``Normal(0, weight_scale)``."""
        return dist.Normal(0.0, self.weight_scale)

    def sample(self, num_states: int, in_dim: int) -> dict:
        K, P = num_states, self._num_features(in_dim)
        R = numpyro.sample(
            "trans_logits", dist.Normal(0.0, self.logit_scale).expand([K, K]).to_event(2)
        )
        W = numpyro.sample("trans_source_weights",
                           self.weight_prior().expand([K, K, P]).to_event(3))
        return {"trans_logits": R, "trans_source_weights": W}

    def init(self, key, num_states: int, in_dim: int) -> dict:
        K, P = num_states, self._num_features(in_dim)
        return {"trans_logits": jnp.log(0.9 * jnp.eye(K) + 0.1 / K),
                "trans_source_weights": 0.01 * jax.random.normal(key, (K, K, P))}

    def logits(self, params: dict, inputs):
        """``inputs (..., D+U)`` -> ``(..., K, K)`` unnormalised logits."""
        feats = self._features(inputs)
        return params["trans_logits"] + jnp.einsum("...p,ijp->...ij", feats,
                                                   params["trans_source_weights"])

    def log_trans(self, params: dict, inputs):
        """``inputs (..., D+U)`` the standardised [x_{t-1}, u_{t-1}] -> (..., K, K)."""
        return jax.nn.log_softmax(self.logits(params, inputs), axis=-1)

    # ---- M-step -------------------------------------------------------------------------------
    def init_opt(self, params, key):
        return SourceOptState(jnp.ones((), bool))

    def expected_log_trans(self, params: dict, stats: TransitionStats, inputs):
        """``sum_t sum_ij xi_t(i, j) log p(z_{t+1} = j | z_t = i, v_t)`` from the per-step
        pairwise marginals ``stats.pairwise (N, T-1, K, K)`` (zero at padded steps)."""
        return jnp.sum(stats.pairwise * self.log_trans(params, inputs))

    def m_step(self, params, opt_state: SourceOptState, stats: TransitionStats, inputs):
        """``num_steps`` L-BFGS iterations on the expected log transition + log prior from the
        current ``params``; the result is kept only if it does not lower that objective."""
        if stats.pairwise is None:
            raise ValueError("stats.pairwise: SourceRecurrent needs the per-step pairwise "
                             "marginals (it declares pairwise='per_step')")
        K, P = stats.total.shape[-1], inputs.shape[-1]

        def objective(p):
            prior = log_density(lambda: self.sample(K, P), (), {}, p)[0]
            return self.expected_log_trans(p, stats, inputs) + prior

        opt, step = lbfgs_step(lambda p: -objective(p))
        (new, _), _ = jax.lax.scan(step, (params, opt.init(params)), None, length=self.num_steps)
        before, after = objective(params), objective(new)
        better = jnp.isfinite(after) & (after >= before)
        out = jax.tree.map(lambda a, b: jnp.where(better, a, b), new, params)
        # at the optimum L-BFGS may land a rounding error below: unchanged, but not a stall
        same = jnp.abs(after - before) <= 1e-12 * jnp.maximum(jnp.abs(before), 1.0)
        return out, SourceOptState(better | same)
