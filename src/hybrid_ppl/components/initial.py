"""Initial state: ``z_0 ~ Cat(pi)``, and ``x_t | z_t ~ N(mu_z, Omega_z)`` for the first L steps
(the steps the L-lag dynamics cannot explain).

Sites: ``init_probs (K,)`` ~ Dirichlet(concentration), and ``init_weights (K, D, 1)`` (= mu),
``init_cov (K, D, D)`` (= Omega) from a normal-inverse-Wishart prior (the regression block on the
constant feature 1).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import jax.numpy as jnp
import numpyro
import numpyro.distributions as dist

from ..data import is_real
from .base import register_site_dims
from .regression import GaussianRegression, m_step_route

_PREFIX = "init"
register_site_dims({"init_probs": ("state",),
                    "init_weights": ("state", "obs_dim", "init_feature"),
                    "init_cov": ("state", "obs_dim", "obs_dim_bis"),
                    "init_var": ("state", "obs_dim")})


@dataclass(frozen=True)
class InitialState:
    """Args: concentration (>= 1, so the MAP exists; 2 = add-one smoothing); gaussian prior."""

    concentration: float = 2.0
    gaussian: GaussianRegression = field(
        default_factory=lambda: GaussianRegression(weight_precision=1e-2, noise_scale=1.0)
    )

    def __post_init__(self):
        if not (is_real(self.concentration) and self.concentration >= 1.0):
            raise ValueError(f"concentration: expected a finite number >= 1, got "
                             f"{self.concentration!r}")
        if not isinstance(self.gaussian, GaussianRegression):
            raise ValueError(f"gaussian: expected a GaussianRegression, got {self.gaussian!r}")

    def sample(self, num_states: int, obs_dim: int) -> dict:
        alpha = jnp.full(num_states, self.concentration)
        probs = numpyro.sample("init_probs", dist.Dirichlet(alpha))
        return {"init_probs": probs, **self.gaussian.sample(_PREFIX, num_states, obs_dim, 1)}

    def init(self, num_states: int, obs_dim: int) -> dict:
        return {
            "init_probs": jnp.full(num_states, 1.0 / num_states),
            **self.gaussian.init(_PREFIX, num_states, obs_dim, 1),
        }

    def log_pi0(self, params: dict):
        """(K,) log p(z_0)."""
        return jnp.log(params["init_probs"])

    def mean(self, params: dict):
        """(K, D) the mean ``mu_k`` of the first L states."""
        return params["init_weights"][..., 0]

    def covariance(self, params: dict):
        """(K, D, D) their covariance ``Omega_k``."""
        return self.gaussian.covariance(params, _PREFIX)

    def log_lik(self, params: dict, obs):
        """(..., K) log N(x | mu_k, Omega_k) for obs (..., D)."""
        return self.gaussian.log_lik(params, _PREFIX, jnp.ones(obs.shape[:-1] + (1,)), obs)

    def m_step(self, first, weights, obs, params=None) -> dict:
        """MAP from p(z_0 | data) ``first (N, K)`` and responsibilities ``weights (N, T, K)``
        (zero outside the initial steps) over ``obs (N, T, D)``; ``params``: the current
        estimate (a non-conjugate ``gaussian`` prior climbs from it)."""
        counts = first.sum(0) + self.concentration - 1.0
        gauss = self.gaussian.m_step(_PREFIX, weights, jnp.ones(obs.shape[:-1] + (1,)), obs,
                                     params=params)
        return {"init_probs": counts / counts.sum(), **gauss}

    @property
    def m_step_route(self) -> str:
        """The Gaussian's route (the probabilities are always closed form)."""
        return m_step_route(self.gaussian)
