"""Auto-regressive dynamics with multivariate Student-t noise, fitted by EM with latent scale
weights.

For t >= L, with z = z_t and the features ``X_t`` of :class:`~hybrid_ppl.components.AutoRegressive`:

    x_t | z = k  ~  StudentT_D(nu, W_k X_t, Sigma_k)

i.e. the Gaussian scale mixture ``x_t | w ~ N(W_k X_t, Sigma_k / w)``, ``w ~ Gamma(nu/2, nu/2)``.
Same sites as the Gaussian dynamics (``dyn_weights``, ``dyn_cov`` -- here the *scale* matrix,
whose covariance is ``nu / (nu - 2) Sigma`` for nu > 2 -- or ``dyn_var``) and the same
matrix-normal / inverse-Wishart prior; ``nu`` (``dof``) is a fixed hyperparameter.

EM: given the regime responsibilities ``gamma_t(k)``, the expected scale weights are
``E[w_tk | x_t, z_t = k] = (nu + D) / (nu + delta_tk)`` with ``delta_tk`` the Mahalanobis
distance of the residual, and the M-step for (W, Sigma) given them is the conjugate weighted
regression: the quadratic terms weighted by ``gamma_t(k) E[w_tk]``, the log-determinant by
``gamma_t(k)``. Each M-step runs ``inner_steps`` such reweightings (each is an EM step of the
weighted Student-t regression, so it cannot lower ``sum_tk gamma_t(k) log t(x_t) + log prior``),
starting from the better of the current estimate and the Gaussian closed form, and keeps the
result only if it does not lower that objective: a generalised M-step, so EM stays monotone.
A gross outlier gets a weight ~ (nu + D) / delta, so it barely moves the fit.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpyro.distributions as dist
from jax.scipy.special import gammaln
from numpyro.infer.util import log_density

from ..data import is_int, is_real
from .dynamics import _PREFIX, AutoRegressive


@dataclass(frozen=True)
class StudentTAutoRegressive(AutoRegressive):
    """:class:`~hybrid_ppl.components.AutoRegressive` with multivariate Student-t noise.

    Args (besides those of AutoRegressive): dof (nu > 0, fixed); inner_steps (>= 1)
    reweighting steps per M-step. The prior must be the conjugate
    :class:`~hybrid_ppl.components.GaussianRegression` (its closed form is what each
    reweighting solves).
    """

    dof: float = 4.0
    inner_steps: int = 3

    def __post_init__(self):
        super().__post_init__()
        if not (is_real(self.dof) and self.dof > 0):
            raise ValueError(f"dof: expected a positive finite number, got {self.dof!r}")
        if not is_int(self.inner_steps, 1):
            raise ValueError(f"inner_steps: expected an integer >= 1, got {self.inner_steps!r}")
        if not self.prior.conjugate:
            raise ValueError(f"prior: StudentTAutoRegressive needs the conjugate "
                             f"GaussianRegression prior, got {type(self.prior).__name__}")

    @property
    def m_step_route(self) -> str:
        return f"closed form (Student-t scale weights, {self.inner_steps} reweightings)"

    # ---- likelihood ----------------------------------------------------------------------------
    def _mahalanobis(self, params: dict, X, obs):
        """``delta (..., K)`` of the residuals and ``logdet (K,)`` of the scale matrices."""
        return self.prior.mahalanobis(params, _PREFIX, X, obs)

    def log_lik(self, params: dict, X, obs):
        """(..., K) log StudentT_D(x_t | nu, W_k X_t, Sigma_k)."""
        nu, D = float(self.dof), obs.shape[-1]
        delta, logdet = self._mahalanobis(params, X, obs)
        const = gammaln((nu + D) / 2) - gammaln(nu / 2) - 0.5 * D * math.log(nu * math.pi)
        return const - 0.5 * logdet - 0.5 * (nu + D) * jnp.log1p(delta / nu)

    def distribution(self, params: dict, mean, cov):
        """The law of x_t in one regime: ``StudentT_D(nu, mean, cov)`` (cov the scale)."""
        return dist.MultivariateStudentT(float(self.dof), mean, jnp.linalg.cholesky(cov))

    def scale_weights(self, params: dict, X, obs):
        """``E[w | x_t, z_t = k] = (nu + D) / (nu + delta_tk)`` -> (..., K)."""
        delta, _ = self._mahalanobis(params, X, obs)
        return (self.dof + obs.shape[-1]) / (self.dof + delta)

    # ---- M-step ----------------------------------------------------------------------------------
    def _weighted_map(self, gamma, w, X, y, pooled):
        """Joint MAP of (W, Sigma) per regime under the conjugate prior for the scale mixture
        with known scale weights: quadratic terms weighted by ``gamma * w``, log-determinants by
        ``gamma`` (``w=None``: the Gaussian closed form)."""
        return self.prior._closed_form(_PREFIX, gamma, X, y, pooled, scale_weights=w)

    def m_step(self, weights, X, obs, pooled=None, params=None) -> dict:
        """Generalised M-step from responsibilities ``weights (N, T, K)``: ``inner_steps``
        reweightings of the conjugate regression from the better of ``params`` (the estimate
        the E-step used) and the Gaussian closed form; never lowers the objective."""
        K, D, F = weights.shape[-1], obs.shape[-1], X.shape[-1]

        def objective(sites):
            prior = log_density(
                lambda: self.prior.sample(_PREFIX, K, D, F, pooled), (), {}, sites)[0]
            return jnp.sum(weights * self.log_lik(sites, X, obs)) + prior

        def better(a, fa, b, fb):  # a where it is at least as good as b (and finite)
            ok = jnp.isfinite(fa) & (fa >= fb)
            return jax.tree.map(lambda u, v: jnp.where(ok, u, v), a, b), jnp.where(ok, fa, fb)

        x0 = self._weighted_map(weights, None, X, obs, pooled)
        f0 = objective(x0)
        if params is not None:
            current = {k: params[k] for k in x0}
            x0, f0 = better(current, objective(current), x0, f0)

        def reweight(sites, _):
            w = self.scale_weights(sites, X, obs)
            return self._weighted_map(weights, w, X, obs, pooled), None

        new, _ = jax.lax.scan(reweight, x0, None, length=self.inner_steps)
        return better(new, objective(new), x0, f0)[0]
