"""Closed-loop (endogenous) controls: ``u_t | z_t, x_t ~ N(K_z phi(x_t) + sum_m H_{z,m} x_{t-m}
+ k_z, Sigma_z)`` for t >= M (M = lags; the first M actions are conditioned on).

Stored as ``ctrl_weights (K, U, G)`` over ``G_t = [phi(x_t), x_{t-1}, ..., x_{t-M}, 1]`` with
``phi`` the identity (degree 1) or all monomials up to ``degree``, and ``ctrl_cov (K, U, U)``.
Its likelihood enters the forward-backward pass, so dynamics and controllers are inferred jointly.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import jax.numpy as jnp
import numpy as np

from ..data import is_int
from .base import register_site_dims
from .features import monomials
from .regression import GaussianRegression, m_step_route

_PREFIX = "ctrl"
register_site_dims({"ctrl_weights": ("state", "act_dim", "ctrl_feature"),
                    "ctrl_cov": ("state", "act_dim", "act_dim_bis"),
                    "ctrl_var": ("state", "act_dim")})


@dataclass(frozen=True)
class LinearFeedback:
    """Args: degree of phi; lags M (0 = Markovian, 1 = the paper's 1-step auto-regressive);
    affine (include k); prior.

    With a spec's angles (``RARHMM(angles=...)``) ``phi`` sees the angle of ``x_t`` as observed,
    wrapped (a controller on the wrapped angle, as the paper's in its coordinates), and the
    lags ``x_{t-1}, ..., x_{t-M}`` unwrapped onto it in turn (``RARHMM.window``), so a term
    such as ``H (x_t - x_{t-1})``, a velocity, does not jump where the angle wraps."""

    degree: int = 1
    lags: int = 0
    affine: bool = True
    prior: GaussianRegression = field(
        default_factory=lambda: GaussianRegression(noise_scale=1e-4)
    )

    def __post_init__(self):
        for name, low in (("degree", 1), ("lags", 0)):
            if not is_int(getattr(self, name), low):
                raise ValueError(f"{name}: expected an integer >= {low}, got "
                                 f"{getattr(self, name)!r}")
        if not isinstance(self.affine, (bool, np.bool_)):
            raise ValueError(f"affine: expected a bool, got {self.affine!r}")
        if not isinstance(self.prior, GaussianRegression):
            raise ValueError(f"prior: expected a GaussianRegression, got {self.prior!r}")

    def phi(self, x):
        """Polynomial features of the state (..., D) -> (..., P)."""
        return monomials(x, self.degree)

    def features(self, x, history):
        """``x (..., D)`` and ``history (..., M, D)`` (x_{t-1}, ..., x_{t-M}) -> (..., G)."""
        parts = [self.phi(x), history.reshape(history.shape[:-2] + (-1,))]
        if self.affine:
            parts.append(jnp.ones(x.shape[:-1] + (1,)))
        return jnp.concatenate(parts, -1)

    def num_features(self, obs_dim: int) -> int:
        return self.features(jnp.zeros((obs_dim,)), jnp.zeros((self.lags, obs_dim))).shape[-1]

    def sample(self, num_states: int, obs_dim: int, act_dim: int) -> dict:
        return self.prior.sample(_PREFIX, num_states, act_dim, self.num_features(obs_dim))

    def init(self, num_states: int, obs_dim: int, act_dim: int) -> dict:
        return self.prior.init(_PREFIX, num_states, act_dim, self.num_features(obs_dim))

    def mean(self, params: dict, G):
        return jnp.einsum("...g,kug->...ku", G, params["ctrl_weights"])

    def covariance(self, params: dict):
        return self.prior.covariance(params, _PREFIX)

    def log_lik(self, params: dict, G, act):
        return self.prior.log_lik(params, _PREFIX, G, act)

    def m_step(self, weights, G, act, params=None) -> dict:
        return self.prior.m_step(_PREFIX, weights, G, act, params=params)

    @property
    def m_step_route(self) -> str:
        return m_step_route(self.prior)

    def matrices(self, params: dict, obs_dim: int) -> dict:
        """Named blocks of ``u = K phi(x_t) + sum_m H_m x_{t-m} + k``: ``K (K, U, P)`` on the
        features ``phi`` (P = D for degree 1), ``H (K, M, U, D)``, ``k (K, U)``, ``Sigma (K, U,
        U)``."""
        W = params["ctrl_weights"]
        P, M, D = self.num_features(obs_dim) - obs_dim * self.lags - int(self.affine), \
            self.lags, obs_dim
        H = W[..., P : P + M * D].reshape(W.shape[:2] + (M, D)).transpose(0, 2, 1, 3)
        k = W[..., -1] if self.affine else jnp.zeros(W.shape[:2])
        return {"K": W[..., :P], "H": H, "k": k, "Sigma": self.covariance(params)}
