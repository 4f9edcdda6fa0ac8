"""Conjugate linear-Gaussian regression, one per discrete state.

    y | X, z=k  ~  N(W_k X, Sigma_k),        W_k (D, F),  X (F,)

with the matrix-normal / inverse-Wishart prior

    Sigma_k ~ IW(nu, psi I),   nu = D + noise_dof          (noise="full")
    sigma2_kd ~ InvGamma(noise_dof / 2, psi / 2)           (noise="diag")
    W_k | Sigma_k ~ MN(M0, Sigma_k, P^-1),   P = weight_precision R + shrinkage G

where ``M0 (D, F)`` and ``G (F, F)`` come from ONE least-squares fit pooled over all the data
(:class:`PooledFit`: its weights and the mean of X X^T) when ``shrinkage > 0``, and ``M0 = 0``
otherwise. ``shrinkage`` is a number of pseudo-observations spread like the data and explained
by the pooled fit (a Zellner-style g-prior): a regime keeps its own dynamics where it has data
and falls back to the pooled fit in the directions it has not seen, which is what keeps its
forecasts sane outside its own training region. The ridge ``R`` is ``I`` (``ridge="absolute"``,
the default: in the data's units) or ``diag(G)`` (``"relative"``: in each feature's own mean
square, so the fit does not depend on the units; :func:`check_ridge` warns where the absolute
one is not negligible against the data).

This block is shared by the initial-state Gaussian (X = [1]), the auto-regressive dynamics
(X = [x_{t-1}, ..., x_{t-L}, u_{t-1}, 1]) and the feedback controls (X = [phi(x_t), ..., 1]).
Because the prior on W is scaled by Sigma, the joint MAP of (W, Sigma) given weighted
sufficient statistics is closed form, and it is an exact maximiser of the EM objective
(expected complete-data log likelihood plus log prior), so EM stays monotone.

Any other prior is a subclass that overrides :meth:`GaussianRegression.sample_weights` (or
``sample``) with NumPyro sites of its own, e.g. heavier tails or regimes shrunk towards a shared
mean. The NumPyro model, MAP and NUTS use it as written; EM maximises such a block by L-BFGS
steps instead of the closed form (:func:`gradient_m_step`, still monotone) and says so
(``RARHMM.m_steps``).
"""

from __future__ import annotations

import functools
import math
import warnings
from dataclasses import dataclass
from typing import Literal, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import numpyro
import numpyro.distributions as dist
from numpyro import handlers
from numpyro.distributions.transforms import biject_to
from numpyro.infer import init_to_median
from numpyro.infer.util import log_density

from ..data import is_real
from ..optim import lbfgs_step

_LOG_2PI = math.log(2.0 * math.pi)


class PooledFit(NamedTuple):
    """ONE least-squares fit ``y ~ X`` pooled over every regime's data: the data statistics a
    relative prior is scaled by. ``weights (D, F)``, ``gram (F, F)`` (the mean of X X^T over the
    data) and ``noise ()`` (its residual variance: the data's noise level). From
    :func:`pooled_fit`; a traced argument, so one compiled program serves every dataset."""

    weights: jax.Array
    gram: jax.Array
    noise: jax.Array

    @classmethod
    def unit(cls, out_dim: int, in_dim: int, noise=1.0) -> PooledFit:
        """Statistics without data: zero weights, identity gram, the given noise level."""
        return cls(jnp.zeros((out_dim, in_dim)), jnp.eye(in_dim), jnp.asarray(noise, float))


def pooled_fit(X, y, mask, rounds: int = 2) -> PooledFit:
    """:class:`PooledFit` of ``y (N, T, D) ~ X (N, T, F)`` over the steps where ``mask (N,
    T)``, robust to rare jumps: refitted ``rounds`` times without the steps whose residual
    exceeds 3 robust SDs (1.4826 MAD) on any coordinate (angle wraps, bounces, clip events).
    ``noise`` is the smallest per-coordinate residual variance of the final fit. Jittable.

    Measured (benchmarks/README.md): the noise recovers 1e-4 on the pendulum and cart-pole
    and 1e-16 on the bouncing ball from exploration data; the untrimmed residual would be 0.17
    (pendulum joint: the wraps) or 4.1 (ball: the bounces)."""
    F, D = X.shape[-1], y.shape[-1]
    X, Y = X.reshape(-1, F), y.reshape(-1, D)
    valid = mask.reshape(-1)
    keep = valid

    def fit(keep):
        w = keep.astype(X.dtype)[:, None]
        A = (X * w).T @ X
        A = A + 1e-12 * (jnp.trace(A) / F + 1.0) * jnp.eye(F)  # constant input columns
        return jnp.linalg.solve(A, (X * w).T @ Y).T  # (D, F)

    for _ in range(rounds):
        r = jnp.where(keep[:, None], Y - X @ fit(keep).T, jnp.nan)
        sd = 1.4826 * jnp.nanmedian(jnp.abs(r - jnp.nanmedian(r, 0)), 0)
        keep = keep & jnp.all(jnp.abs(r) <= 3.0 * sd, -1)
    W = fit(keep)
    r = Y - X @ W.T
    w = keep.astype(X.dtype)[:, None]
    n = jnp.maximum(jnp.sum(w), 1.0)
    var = jnp.sum(w * (r - jnp.sum(w * r, 0) / n) ** 2, 0) / n
    v = valid.astype(X.dtype)[:, None]
    gram = (X * v).T @ X / jnp.maximum(jnp.sum(v), 1.0)
    return PooledFit(W, gram, jnp.maximum(jnp.min(var), 1e-30))


def check_ridge(prior, pooled: PooledFit, num_steps: int, name: str = "dynamics") -> None:
    """Warn where an absolute ridge (``weight_precision``) holds more than 0.1 % of the data's
    weight on some feature, ``weight_precision > 1e-3 num_steps G_jj``: data in small units
    (or few steps), whose dynamics the prior would then shrink towards zero."""
    if getattr(prior, "ridge", None) != "absolute":
        return
    diag = np.asarray(jax.device_get(jnp.diag(pooled.gram)))
    weak = (diag > 0) & (prior.weight_precision > 1e-3 * num_steps * diag)
    if np.any(weak):
        warnings.warn(f"{name}: the ridge weight_precision={prior.weight_precision:g} is not "
                      f"negligible against the data on features {np.flatnonzero(weak).tolist()} "
                      f"(mean squares {diag[weak].tolist()} over {num_steps} steps); rescale the "
                      "data or use GaussianRegression(ridge='relative')", stacklevel=3)


@dataclass(frozen=True)
class GaussianRegression:
    """Prior settings of a per-state linear-Gaussian regression.

    Args:
        weight_precision: prior precision of the weights relative to the noise (ridge strength).
        noise_scale: psi, the prior scale of the noise covariance (psi I); ``None`` makes it
            relative to the data: ``psi = (noise_dof - 1) * pooled.noise``, i.e. about
            ``noise_dof - 1`` pseudo-observations at the noise level the data show.
        noise_dof: prior degrees of freedom added to D (IW) or twice the InvGamma shape (diag).
        noise: "full" covariance or "diag"onal variances.
        shrinkage: pseudo-observations of the pooled fit every regime's weights are shrunk to
            (0: none, the prior mean is 0).
        ridge: "absolute" (``weight_precision I``) or "relative" (``weight_precision
            diag(G)``, each feature's own mean square: independent of the data's units).

    A relative noise prior and shrinkage need the data statistics, a :class:`PooledFit`
    passed as ``pooled`` to ``sample``/``m_step``/``init`` (``Design.pooled``).
    """

    weight_precision: float = 1e-6
    noise_scale: float | None = 1e-8
    noise_dof: float = 2.0
    noise: Literal["full", "diag"] = "full"
    shrinkage: float = 0.0
    ridge: Literal["absolute", "relative"] = "absolute"

    def __post_init__(self):
        if self.noise not in ("full", "diag"):
            raise ValueError(f"noise: expected 'full' or 'diag', got {self.noise!r}")
        if self.ridge not in ("absolute", "relative"):
            raise ValueError(f"ridge: expected 'absolute' or 'relative', got {self.ridge!r}")
        if not (is_real(self.shrinkage) and self.shrinkage >= 0):
            raise ValueError(f"shrinkage: expected a finite number >= 0, got {self.shrinkage!r}")
        for name in ("weight_precision", "noise_dof", "noise_scale"):
            value = getattr(self, name)
            if value is None and name == "noise_scale":
                if not self.noise_dof > 1:
                    raise ValueError("noise_dof: a relative noise prior (noise_scale=None) "
                                     f"needs noise_dof > 1, got {self.noise_dof}")
            elif not (is_real(value) and value > 0):
                raise ValueError(f"{name}: expected a positive finite number, got {value!r}")

    @property
    def relative(self) -> bool:
        """Whether the prior needs the data statistics (:class:`PooledFit`)."""
        return self.noise_scale is None or self.shrinkage > 0 or self.ridge == "relative"

    def psi(self, pooled: PooledFit | None = None):
        """The prior scale of the noise: ``noise_scale``, or relative to ``pooled.noise``."""
        if self.noise_scale is not None:
            return self.noise_scale
        if pooled is None:
            raise ValueError("pooled: a relative noise prior (noise_scale=None) needs the "
                             "data's pooled fit (Design.pooled)")
        return (self.noise_dof - 1.0) * pooled.noise

    def weight_prior(self, pooled: PooledFit | None, out_dim: int, in_dim: int):
        """The weights' prior mean ``M0 (D, F)`` and column precision ``P (F, F)``."""
        P = self.weight_precision * jnp.eye(in_dim)
        if self.ridge == "relative":
            if pooled is None:
                raise ValueError("pooled: a relative ridge needs the data's pooled fit "
                                 "(Design.pooled)")
            scale = jnp.diag(pooled.gram)
            P = P * jnp.where(scale > 0, scale, 1.0)
        if not self.shrinkage:
            return jnp.zeros((out_dim, in_dim)), P
        if pooled is None:
            raise ValueError("pooled: a prior with shrinkage > 0 needs the data's pooled fit "
                             "(Design.pooled)")
        return pooled.weights, P + self.shrinkage * pooled.gram

    # ---- NumPyro sites ------------------------------------------------------------------
    def sample(self, prefix: str, num_states: int, out_dim: int, in_dim: int,
               pooled: PooledFit | None = None) -> dict:
        """Sample sites ``{prefix}_cov`` (K, D, D) or ``{prefix}_var`` (K, D), then
        ``{prefix}_weights`` (K, D, F) by :meth:`sample_weights`. Returns the values keyed by site
        name (the sites a subclass adds, e.g. hyperparameters, are in the trace only)."""
        K, D, F = num_states, out_dim, in_dim
        if self.noise == "full":
            cov = numpyro.sample(
                f"{prefix}_cov",
                dist.InverseWishart(D + self.noise_dof, self.psi(pooled) * jnp.eye(D))
                .expand([K]).to_event(1),
            )
            row_tril = jnp.linalg.cholesky(cov)
            noise = {f"{prefix}_cov": cov}
        else:
            var = numpyro.sample(
                f"{prefix}_var",
                dist.InverseGamma(self.noise_dof / 2, self.psi(pooled) / 2)
                .expand([K, D]).to_event(2),
            )
            row_tril = jnp.sqrt(var)[..., None] * jnp.eye(D)
            noise = {f"{prefix}_var": var}
        weights = self.sample_weights(prefix, (K, D, F), row_tril, pooled)
        return {f"{prefix}_weights": weights, **noise}

    def sample_weights(self, prefix: str, shape: tuple[int, int, int], noise_tril,
                       pooled: PooledFit | None = None):
        """The weight site ``{prefix}_weights`` of ``shape (K, D, F)`` given the Cholesky
        factors ``noise_tril (K, D, D)`` of the noise: the conjugate ``MN(M0, Sigma_k,
        P^-1)`` (:meth:`weight_prior`). Override it (or :meth:`sample`) to use any other
        NumPyro prior; EM then maximises the block by gradient steps (:attr:`conjugate`)."""
        M0, P = self.weight_prior(pooled, shape[1], shape[2])
        col_tril = jnp.linalg.cholesky(jnp.linalg.inv(P))
        return numpyro.sample(
            f"{prefix}_weights",
            dist.MatrixNormal(jnp.broadcast_to(M0, shape), noise_tril, col_tril).to_event(1),
        )

    @property
    def conjugate(self) -> bool:
        """Whether :meth:`m_step` is the closed form: False when a subclass overrides the prior
        (:meth:`sample`, :meth:`sample_weights`) or the likelihood (:meth:`log_lik`) below the
        class that defines ``m_step``."""
        return not overrides_below(type(self), "m_step", ("sample", "sample_weights", "log_lik"))

    # ---- likelihood ---------------------------------------------------------------------
    def covariance(self, params: dict, prefix: str):
        """(K, D, D) noise covariance from either parameterisation."""
        if self.noise == "full":
            return params[f"{prefix}_cov"]
        var = params[f"{prefix}_var"]
        return var[..., None] * jnp.eye(var.shape[-1])

    def mahalanobis(self, params: dict, prefix: str, X, y):
        """``(delta (..., K), logdet (K,))``: the squared Mahalanobis distance of the residuals
        ``y - W_k X`` under ``Sigma_k`` and ``log det Sigma_k``; X (..., F), y (..., D)."""
        W = params[f"{prefix}_weights"]
        resid = y[..., None, :] - jnp.einsum("...f,kdf->...kd", X, W)
        if self.noise == "full":
            L = jnp.linalg.cholesky(params[f"{prefix}_cov"])  # (K, D, D)
            D = L.shape[-1]
            L_inv = jax.scipy.linalg.solve_triangular(L, jnp.broadcast_to(jnp.eye(D), L.shape),
                                                      lower=True)
            logdet = 2.0 * jnp.sum(jnp.log(jnp.diagonal(L, axis1=-2, axis2=-1)), -1)
            return jnp.sum(jnp.einsum("kde,...ke->...kd", L_inv, resid) ** 2, -1), logdet
        var = params[f"{prefix}_var"]
        return jnp.sum(resid**2 / var, -1), jnp.sum(jnp.log(var), -1)

    def log_lik(self, params: dict, prefix: str, X, y):
        """log N(y | W_k X, Sigma_k) for every state: X (..., F), y (..., D) -> (..., K)."""
        quad, logdet = self.mahalanobis(params, prefix, X, y)
        D = y.shape[-1]
        return -0.5 * (D * _LOG_2PI + logdet + quad)

    # ---- M-step ---------------------------------------------------------------------------
    gradient_steps = 50  # L-BFGS iterations of a non-conjugate block's M-step

    def m_step(self, prefix: str, weights, X, y, pooled: PooledFit | None = None,
               params=None) -> dict:
        """MAP of the block's sites given responsibilities ``weights (..., K)`` over data
        ``X (..., F)``, ``y (..., D)`` (weights are zero where a step does not apply): the closed
        form when :attr:`conjugate`, otherwise :func:`gradient_m_step` from the current
        ``params`` (a monotone generalised M-step)."""
        closed = self._closed_form(prefix, weights, X, y, pooled)
        if self.conjugate:
            return closed
        if params is None:
            raise ValueError(f"params: the non-conjugate prior {type(self).__name__} climbs from "
                             "the current estimate")
        return gradient_m_step(self, prefix, params, weights, X, y, pooled, closed)

    def _closed_form(self, prefix: str, weights, X, y, pooled: PooledFit | None = None,
                     scale_weights=None) -> dict:
        """Joint MAP of (W, Sigma) per state under the conjugate prior. ``scale_weights`` (as
        ``weights``): known precision scales of a Gaussian scale mixture (a Student-t's latent
        weights), which weight the quadratic terms but not the counts."""
        F, D = X.shape[-1], y.shape[-1]
        psi = self.psi(pooled)
        M0, P = self.weight_prior(pooled, D, F)
        lead = "".join(chr(ord("a") + i) for i in range(X.ndim - 1))
        n = jnp.einsum(f"{lead}k->k", weights)
        if scale_weights is not None:
            weights = weights * scale_weights
        Sxx = jnp.einsum(f"{lead}k,{lead}f,{lead}g->kfg", weights, X, X)
        Syx = jnp.einsum(f"{lead}k,{lead}d,{lead}f->kdf", weights, y, X)
        A, B = Sxx + P, Syx + M0 @ P
        W = jnp.swapaxes(jnp.linalg.solve(A, jnp.swapaxes(B, -1, -2)), -1, -2)
        # the weighted residual scatter plus the prior's, summed directly: PSD by construction
        # and exact at any noise level (Syy + M0 P M0^T - W A W^T, its algebraic equal, loses
        # everything to cancellation when the noise is 1e-16 of the signal, as the ball's is)
        r = y[..., None, :] - jnp.einsum("...f,kdf->...kd", X, W)
        dW = W - M0
        resid = (jnp.einsum(f"{lead}k,{lead}kd,{lead}ke->kde", weights, r, r)
                 + jnp.einsum("kdf,fg,keg->kde", dW, P, dW))
        if self.noise == "full":
            nu = D + self.noise_dof
            cov = (psi * jnp.eye(D) + resid) / (n + F + nu + D + 1)[:, None, None]
            return {f"{prefix}_weights": W, f"{prefix}_cov": cov}
        a, b = self.noise_dof / 2, psi / 2
        var = (2 * b + jnp.diagonal(resid, axis1=-2, axis2=-1)) / (n + F + 2 * a + 2)[:, None]
        return {f"{prefix}_weights": W, f"{prefix}_var": var}

    def init(self, prefix: str, num_states: int, out_dim: int, in_dim: int,
             pooled: PooledFit | None = None) -> dict:
        """Prior-mode parameters of the conjugate prior (``pooled=None``: unit statistics, for
        shapes); a site only a non-conjugate subclass has starts at its prior median."""
        K, D, F = num_states, out_dim, in_dim
        if pooled is None and self.relative:  # shapes only (no data yet)
            pooled = PooledFit.unit(D, F)
        psi = self.psi(pooled)
        W = jnp.broadcast_to(self.weight_prior(pooled, D, F)[0], (K, D, F))
        if self.noise == "full":
            nu = D + self.noise_dof
            cov = jnp.broadcast_to(psi * jnp.eye(D) / (F + nu + D + 1), (K, D, D))
            base = {f"{prefix}_weights": W, f"{prefix}_cov": cov}
        else:
            a = self.noise_dof / 2
            var = jnp.full((K, D), psi / (F + 2 * a + 2))
            base = {f"{prefix}_weights": W, f"{prefix}_var": var}
        if self.conjugate:
            return base

        def value(site):
            return base[site["name"]] if site["name"] in base else init_to_median(site)

        block = functools.partial(self.sample, prefix, K, D, F, pooled)
        return _sites(handlers.substitute(handlers.seed(block, 0), substitute_fn=value), {})


def gradient_m_step(prior: GaussianRegression, prefix: str, params: dict, weights, X, y,
                    pooled, start: dict) -> dict:
    """Generalised M-step of a regression block under any prior: ``prior.gradient_steps``
    L-BFGS iterations (optax) on ``sum weights * log_lik + log prior`` over the block's sites
    (those ``prior.sample`` creates), in NumPyro's unconstrained space (the MAP itself is of the
    constrained density, as the closed form's). It starts from the better of the current
    ``params`` and ``start`` (the conjugate closed form, a good guess), and keeps the result only
    if it does not lower the objective, so EM stays monotone."""
    K, D, F = weights.shape[-1], y.shape[-1], X.shape[-1]
    block = functools.partial(prior.sample, prefix, K, D, F, pooled)
    trace = _sites(block, params, full=True)
    to = {name: biject_to(site["fn"].support) for name, site in trace.items()}

    def objective(sites):
        data = jnp.sum(weights * prior.log_lik({**params, **sites}, prefix, X, y))
        return data + log_density(block, (), {}, sites)[0]

    def better(a, fa, b, fb):  # a where it is at least as good as b (and finite)
        ok = jnp.isfinite(fa) & (fa >= fb)
        return jax.tree.map(lambda u, v: jnp.where(ok, u, v), a, b), jnp.where(ok, fa, fb)

    current = {name: params[name] for name in trace}
    guess = {**current, **{k: v for k, v in start.items() if k in current}}
    x0, f0 = better(guess, objective(guess), current, objective(current))
    constrain = lambda u: {name: to[name](v) for name, v in u.items()}  # noqa: E731
    opt, step = lbfgs_step(lambda u: -objective(constrain(u)))
    u0 = {name: to[name].inv(v) for name, v in x0.items()}
    (u, _), _ = jax.lax.scan(step, (u0, opt.init(u0)), None, length=prior.gradient_steps)
    new = constrain(u)
    return better(new, objective(new), x0, f0)[0]


def m_step_route(prior: GaussianRegression) -> str:
    """How EM maximises a regression block under ``prior`` (``RARHMM.m_steps``)."""
    return "closed form" if prior.conjugate else \
        f"gradient (L-BFGS: the {type(prior).__name__} prior is not conjugate)"


def _sites(fn, values: dict, full: bool = False) -> dict:
    """The sample sites of ``fn()`` with ``values`` substituted: ``{name: value}`` (or the whole
    trace entries with ``full``)."""
    trace = handlers.trace(handlers.substitute(fn, data=values)).get_trace()
    return {name: site if full else site["value"] for name, site in trace.items()
            if site["type"] == "sample"}


def _defined_by(cls, name: str):
    return next((c for c in cls.__mro__ if name in vars(c)), None)


def overrides_below(cls, solver: str, methods) -> list[str]:
    """The ``methods`` a subclass redefines below the class that defines ``solver`` (e.g. a prior
    ``sample`` overridden while the closed-form ``m_step`` is inherited)."""
    owner = _defined_by(cls, solver)
    out = []
    for method in methods:
        defined = _defined_by(cls, method)
        if owner is not None and defined is not None and defined is not owner \
                and issubclass(defined, owner):
            out.append(method)
    return out
