"""Auto-regressive linear-Gaussian dynamics with exogenous input and affine term.

For t >= L (L = lags), with z = z_t (the regime active at the *target* step):

    x_t = sum_l A_{z,l} x_{t-l} + B_z u_{t-1} + c_z + noise,  noise ~ N(0, Lambda_z)

stored as one weight matrix ``dyn_weights (K, D, F)`` over the features
``X_t = [x_{t-1}, ..., x_{t-L}, u_{t-1}, 1]`` (F = L D + U + 1), and ``dyn_cov (K, D, D)``
(or ``dyn_var (K, D)`` for diagonal noise). In the paper's notation x_{t+1} = A x_t + B u_t + c
with z_{t+1}: the same thing, indexed by the target.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import jax.numpy as jnp
import numpy as np
import numpyro.distributions as dist

from ..data import is_int
from .base import register_site_dims
from .features import monomials, num_monomials
from .regression import GaussianRegression, PooledFit, m_step_route

_PREFIX = "dyn"
register_site_dims({"dyn_weights": ("state", "obs_dim", "dyn_feature"),
                    "dyn_cov": ("state", "obs_dim", "obs_dim_bis"),
                    "dyn_var": ("state", "obs_dim")})


@dataclass(frozen=True)
class AutoRegressive:
    """Args: lags (>= 1); affine (include c); prior (see :class:`GaussianRegression`). The
    default prior is informative but relative to the data (:class:`PooledFit`, ONE trimmed
    least-squares fit pooled over all steps): 23 pseudo-observations at the pooled fit's noise
    level, so a regime cannot collapse onto a few points.

    ``GaussianRegression(noise_scale=None, noise_dof=24.0, shrinkage=50.0)`` also shrinks every
    regime's dynamics to the pooled fit (50 pseudo-observations), so a regime extrapolates like
    the pooled fit where it has no data of its own. Measured over 20 data draws
    (benchmarks/README.md): in the pendulum's and cart-pole's trig spaces it cuts the
    worst-case forecast error 2-4x; a rare discontinuous regime (the ball's bounce, the angle
    wrap of a joint space) it pulls onto the pooled dynamics, which ruins those forecasts. So
    it is off by default, and the identification study turns it on for the trig tasks."""

    lags: int = 1
    affine: bool = True
    prior: GaussianRegression = field(
        default_factory=lambda: GaussianRegression(noise_scale=None, noise_dof=24.0)
    )

    def __post_init__(self):
        if not is_int(self.lags, 1):
            raise ValueError(f"lags: expected an integer >= 1, got {self.lags!r}")
        if not isinstance(self.affine, (bool, np.bool_)):
            raise ValueError(f"affine: expected a bool, got {self.affine!r}")
        if not isinstance(self.prior, GaussianRegression):
            raise ValueError(f"prior: expected a GaussianRegression, got {self.prior!r}")

    def num_features(self, obs_dim: int, act_dim: int) -> int:
        return self.lags * obs_dim + act_dim + int(self.affine)

    def features(self, history, u):
        """Regression features from ``history (..., L, D)`` (newest first: x_{t-1}, ..., x_{t-L})
        and the previous action ``u (..., U)`` -> (..., F)."""
        parts = [history.reshape(history.shape[:-2] + (-1,)), u]
        if self.affine:
            parts.append(jnp.ones(u.shape[:-1] + (1,)))
        return jnp.concatenate(parts, -1)

    def sample(self, num_states: int, obs_dim: int, act_dim: int,
               pooled: PooledFit | None = None, in_dim: int | None = None) -> dict:
        F = self.num_features(obs_dim if in_dim is None else in_dim, act_dim)
        return self.prior.sample(_PREFIX, num_states, obs_dim, F, pooled)

    def init(self, num_states: int, obs_dim: int, act_dim: int,
             pooled: PooledFit | None = None, in_dim: int | None = None) -> dict:
        F = self.num_features(obs_dim if in_dim is None else in_dim, act_dim)
        return self.prior.init(_PREFIX, num_states, obs_dim, F, pooled)

    def mean(self, params: dict, X):
        """Per-state predicted mean: X (..., F) -> (..., K, D)."""
        return jnp.einsum("...f,kdf->...kd", X, params["dyn_weights"])

    def covariance(self, params: dict):
        return self.prior.covariance(params, _PREFIX)

    def distribution(self, params: dict, mean, cov):
        """The law of x_t in one regime: ``N(mean, cov)``; ``mean (..., D)``, ``cov (..., D,
        D)``."""
        return dist.MultivariateNormal(mean, cov)

    def log_lik(self, params: dict, X, obs):
        """(..., K) log N(x_t | W_k X_t, Lambda_k)."""
        return self.prior.log_lik(params, _PREFIX, X, obs)

    def m_step(self, weights, X, obs, pooled: PooledFit | None = None, params=None) -> dict:
        return self.prior.m_step(_PREFIX, weights, X, obs, pooled, params)

    @property
    def m_step_route(self) -> str:
        """``"closed form"``, or L-BFGS steps under a non-conjugate prior."""
        return m_step_route(self.prior)

    def matrices(self, params: dict, obs_dim: int, act_dim: int,
                 in_dim: int | None = None) -> dict:
        """Named blocks: ``A (K, L, D, P)``, ``B (K, D, U)``, ``c (K, D)``, with ``P = in_dim``
        the width of a state in the features (default ``D``; a spec's angles add their sines,
        ``RARHMM.embed``)."""
        W = params["dyn_weights"]
        K, D, L = W.shape[0], obs_dim, self.lags
        P = D if in_dim is None else in_dim
        A = W[..., : L * P].reshape(K, D, L, P).transpose(0, 2, 1, 3)
        B = W[..., L * P : L * P + act_dim]
        c = W[..., -1] if self.affine else jnp.zeros((K, D))
        return {"A": A, "B": B, "c": c}


@dataclass(frozen=True)
class PolynomialAutoRegressive(AutoRegressive):
    """Auto-regressive dynamics that are polynomial, not linear, in ``v = [x_{t-1}, ...,
    x_{t-L}, u_{t-1}]``: per regime ``x_t = W_z [monomials(v, degree), 1] + noise``. The
    regression is still linear in ``W``, so EM keeps its closed-form M-step, the priors and the
    shrinkage.

    Args (besides those of :class:`AutoRegressive`): degree (>= 1; 1 is
    :class:`AutoRegressive`). The monomials are of the raw (unstandardised) values, degree 1
    first, so the first ``L D + U`` weights are the linear blocks ``A, B``.

    Why: in trig coordinates ``[cos q, sin q, qdot]`` one Euler step of a pendulum is
    ``cos q' = cos q cos(dt qdot') - sin q sin(dt qdot')``, nearly bilinear in ``(cos q, sin q)``
    and ``qdot``. Piecewise-linear regimes can only approximate that product, while degree 2
    represents it; the regimes are left to what is genuinely switched (saturation, clipping,
    contact)."""

    degree: int = 2

    def __post_init__(self):
        super().__post_init__()
        if not is_int(self.degree, 1):
            raise ValueError(f"degree: expected an integer >= 1, got {self.degree!r}")

    def num_features(self, obs_dim: int, act_dim: int) -> int:
        return num_monomials(self.lags * obs_dim + act_dim, self.degree) + int(self.affine)

    def features(self, history, u):
        """``[monomials([x_{t-1}, ..., x_{t-L}, u], degree), 1]``: (..., L, D), (..., U) ->
        (..., F)."""
        v = jnp.concatenate([history.reshape(history.shape[:-2] + (-1,)), u], -1)
        parts = [monomials(v, self.degree)]
        if self.affine:
            parts.append(jnp.ones(u.shape[:-1] + (1,)))
        return jnp.concatenate(parts, -1)

    def matrices(self, params: dict, obs_dim: int, act_dim: int,
                 in_dim: int | None = None) -> dict:
        """The linear blocks ``A, B, c`` of :meth:`AutoRegressive.matrices` and ``N (K, D,
        M)``, the weights of the monomials of degree >= 2 (in :func:`monomials` order)."""
        out = super().matrices(params, obs_dim, act_dim, in_dim)
        P = self.lags * (obs_dim if in_dim is None else in_dim) + act_dim
        end = params["dyn_weights"].shape[-1] - int(self.affine)
        return out | {"N": params["dyn_weights"][..., P:end]}
