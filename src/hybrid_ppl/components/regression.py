"""Conjugate linear-Gaussian regression, one per discrete state.

    y | X, z=k  ~  N(W_k X, Sigma_k),        W_k (D, F),  X (F,)

with the matrix-normal / inverse-Wishart prior

    Sigma_k ~ IW(nu, psi I),   nu = D + noise_dof          (noise="full")
    sigma2_kd ~ InvGamma(noise_dof / 2, psi / 2)           (noise="diag")
    W_k | Sigma_k ~ MN(0, Sigma_k, I / weight_precision)

This block is shared by the initial-state Gaussian (X = [1]), the auto-regressive dynamics
(X = [x_{t-1}, ..., x_{t-L}, u_{t-1}, 1]) and the feedback controls (X = [phi(x_t), ..., 1]).
Because the prior on W is scaled by Sigma, the joint MAP of (W, Sigma) given weighted
sufficient statistics is closed form, and it is an exact maximiser of the EM objective
(expected complete-data log likelihood plus log prior), so EM stays monotone.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import jax
import jax.numpy as jnp
import numpyro
import numpyro.distributions as dist

_LOG_2PI = math.log(2.0 * math.pi)


@dataclass(frozen=True)
class GaussianRegression:
    """Prior settings of a per-state linear-Gaussian regression.

    Args:
        weight_precision: prior precision of the weights relative to the noise (ridge strength).
        noise_scale: psi, the prior scale of the noise covariance (psi I); ``None`` makes it
            relative to the data: ``psi = (noise_dof - 1) * noise_level``, i.e. about
            ``noise_dof - 1`` pseudo-observations at the noise level the data show (a data
            statistic passed to ``sample``/``m_step``/``init``, see
            :func:`~hybrid_ppl.components.dynamics.noise_level`).
        noise_dof: prior degrees of freedom added to D (IW) or twice the InvGamma shape (diag).
        noise: "full" covariance or "diag"onal variances.
    """

    weight_precision: float = 1e-6
    noise_scale: float | None = 1e-8
    noise_dof: float = 2.0
    noise: Literal["full", "diag"] = "full"

    def __post_init__(self):
        if self.noise not in ("full", "diag"):
            raise ValueError(f"noise: expected 'full' or 'diag', got {self.noise!r}")
        for name in ("weight_precision", "noise_scale", "noise_dof"):
            value = getattr(self, name)
            if value is None and name == "noise_scale":
                if not self.noise_dof > 1:
                    raise ValueError("noise_dof: a relative noise prior (noise_scale=None) "
                                     f"needs noise_dof > 1, got {self.noise_dof}")
                continue
            if not (value > 0 and jnp.isfinite(value)):
                raise ValueError(f"{name}: expected a positive finite number, got {value}")

    def psi(self, noise_level=None):
        """The prior scale of the noise: ``noise_scale``, or relative to ``noise_level``."""
        if self.noise_scale is not None:
            return self.noise_scale
        if noise_level is None:
            raise ValueError("noise_level: a relative noise prior (noise_scale=None) needs the "
                             "data's noise level")
        return (self.noise_dof - 1.0) * noise_level

    # ---- NumPyro sites ------------------------------------------------------------------
    def sample(self, prefix: str, num_states: int, out_dim: int, in_dim: int,
               noise_level=None) -> dict:
        """Sample sites ``{prefix}_cov`` (K, D, D) or ``{prefix}_var`` (K, D), ``{prefix}_weights``
        (K, D, F). Returns the values keyed by site name."""
        K, D, F = num_states, out_dim, in_dim
        col_tril = jnp.eye(F) / jnp.sqrt(self.weight_precision)
        if self.noise == "full":
            cov = numpyro.sample(
                f"{prefix}_cov",
                dist.InverseWishart(D + self.noise_dof, self.psi(noise_level) * jnp.eye(D))
                .expand([K]).to_event(1),
            )
            row_tril = jnp.linalg.cholesky(cov)
            noise = {f"{prefix}_cov": cov}
        else:
            var = numpyro.sample(
                f"{prefix}_var",
                dist.InverseGamma(self.noise_dof / 2, self.psi(noise_level) / 2)
                .expand([K, D]).to_event(2),
            )
            row_tril = jnp.sqrt(var)[..., None] * jnp.eye(D)
            noise = {f"{prefix}_var": var}
        weights = numpyro.sample(
            f"{prefix}_weights",
            dist.MatrixNormal(jnp.zeros((K, D, F)), row_tril, col_tril).to_event(1),
        )
        return {f"{prefix}_weights": weights, **noise}

    # ---- likelihood ---------------------------------------------------------------------
    def covariance(self, params: dict, prefix: str):
        """(K, D, D) noise covariance from either parameterisation."""
        if self.noise == "full":
            return params[f"{prefix}_cov"]
        var = params[f"{prefix}_var"]
        return var[..., None] * jnp.eye(var.shape[-1])

    def log_lik(self, params: dict, prefix: str, X, y):
        """log N(y | W_k X, Sigma_k) for every state: X (..., F), y (..., D) -> (..., K)."""
        W = params[f"{prefix}_weights"]
        resid = y[..., None, :] - jnp.einsum("...f,kdf->...kd", X, W)
        D = y.shape[-1]
        if self.noise == "full":
            L = jnp.linalg.cholesky(params[f"{prefix}_cov"])  # (K, D, D)
            L_inv = jax.scipy.linalg.solve_triangular(L, jnp.broadcast_to(jnp.eye(D), L.shape),
                                                      lower=True)
            logdet = 2.0 * jnp.sum(jnp.log(jnp.diagonal(L, axis1=-2, axis2=-1)), -1)
            quad = jnp.sum(jnp.einsum("kde,...ke->...kd", L_inv, resid) ** 2, -1)
        else:
            var = params[f"{prefix}_var"]
            logdet = jnp.sum(jnp.log(var), -1)
            quad = jnp.sum(resid**2 / var, -1)
        return -0.5 * (D * _LOG_2PI + logdet + quad)

    # ---- closed-form M-step ---------------------------------------------------------------
    def m_step(self, prefix: str, weights, X, y, noise_level=None) -> dict:
        """Joint MAP of (W, Sigma) per state from responsibilities ``weights (..., K)`` over
        data ``X (..., F)``, ``y (..., D)`` (weights are zero where a step does not apply)."""
        F, D = X.shape[-1], y.shape[-1]
        psi = self.psi(noise_level)
        lead = "".join(chr(ord("a") + i) for i in range(X.ndim - 1))
        n = jnp.einsum(f"{lead}k->k", weights)
        Sxx = jnp.einsum(f"{lead}k,{lead}f,{lead}g->kfg", weights, X, X)
        Syx = jnp.einsum(f"{lead}k,{lead}d,{lead}f->kdf", weights, y, X)
        Syy = jnp.einsum(f"{lead}k,{lead}d,{lead}e->kde", weights, y, y)
        A = Sxx + self.weight_precision * jnp.eye(F)
        W = jnp.swapaxes(jnp.linalg.solve(A, jnp.swapaxes(Syx, -1, -2)), -1, -2)
        resid = Syy - jnp.einsum("kdf,kef->kde", W, Syx)  # = Syy - W A W^T at the optimum
        resid = 0.5 * (resid + jnp.swapaxes(resid, -1, -2))
        if self.noise == "full":
            nu = D + self.noise_dof
            cov = (psi * jnp.eye(D) + resid) / (n + F + nu + D + 1)[:, None, None]
            return {f"{prefix}_weights": W, f"{prefix}_cov": cov}
        a, b = self.noise_dof / 2, psi / 2
        var = (2 * b + jnp.diagonal(resid, axis1=-2, axis2=-1)) / (n + F + 2 * a + 2)[:, None]
        return {f"{prefix}_weights": W, f"{prefix}_var": var}

    def init(self, prefix: str, num_states: int, out_dim: int, in_dim: int,
             noise_level=None) -> dict:
        """Prior-mode parameters (used before data is seen)."""
        K, D, F = num_states, out_dim, in_dim
        psi = self.psi(noise_level)
        W = jnp.zeros((K, D, F))
        if self.noise == "full":
            nu = D + self.noise_dof
            cov = jnp.broadcast_to(psi * jnp.eye(D) / (F + nu + D + 1), (K, D, D))
            return {f"{prefix}_weights": W, f"{prefix}_cov": cov}
        a = self.noise_dof / 2
        var = jnp.full((K, D), psi / (F + 2 * a + 2))
        return {f"{prefix}_weights": W, f"{prefix}_var": var}
