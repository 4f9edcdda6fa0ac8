"""Exact Gaussian-process baseline: ``[x_t, u_t] -> x_{t+1}``, one GP per output dimension.

Model of output ``d``, with inputs ``z = (v - loc) / scale`` (``v = [x_t, u_t]``, ``F = D + U``
columns, standardised with the training pairs' statistics)::

    x_{t+1,d} = m_d(v) + s_d (f_d(z) + e),   f_d ~ GP(0, a_d exp(-|(z - z') * w_d|^2 / 2)),
                                              e ~ N(0, n_d)

an ARD RBF kernel (``tinygp.transforms.Linear`` holding the inverse length scales ``w_d (F,)``
around ``kernels.ExpSquared``), signal variance ``a_d``, noise variance ``n_d >= min_noise``.
Rules, and why (measured on the protocol's data; numbers in the commit adding this file):

* **Targets**: the next observation itself; fitted with the system's box
  (``fit_many(..., bounds=hp.envs.limits(...))``) a periodic column's is unwrapped, ``x_t``
  plus the increment taken the short way round (no jump of 2 pi where the angle wraps), and the
  fits forecast inside that box. ``m_d`` is fixed
  beforehand by least squares on all training pairs; ``s_d`` is the residual's standard
  deviation, so every GP sees unit-variance targets. ``mean="linear"`` (default, ``m = A v + c``:
  the GP models what a linear model misses) is never far from the best of the three on the four
  tasks (pendulum / cart-pole, joint / trig; validation rollouts): best on the pendulum, within
  1.2x at h = 25 of ``"delta"`` (``m = x_t + c``) on cart-pole trig and 1.7x of ``"constant"``
  (the GP on the standardised next observation) on cart-pole joint, whereas ``"constant"`` was
  5-10x worse at h = 25 on the trig tasks and ``"delta"`` 1.5x worse on the joint ones.
* **Noise floor** ``min_noise = 0.03`` (a fraction of the residual variance): in joint space the
  wrap of ``theta`` makes ``x_{t+1}`` jump by 2 pi; without a floor the likelihood interpolates
  those jumps noise-free with short length scales and the iterated forecasts leave the data
  (cart-pole joint NMSE > 10 at h = 25). It rarely binds on the trig tasks, whose residuals
  are mostly process noise.
* **Subset for the hyperparameters**: L-BFGS (optax, zoom line search, ``steps`` iterations from
  ``w = 1, a = 1, n = 0.1``) maximises the tinygp log marginal likelihood of a random subset of
  ``subset = 400`` pairs (the same positions in every split, drawn from ``seed``): on all ~2,500
  pairs of a split each gradient costs over a second per output on a CPU. With those
  hyperparameters the GP is then conditioned on **all** pairs (one ``P x P`` Cholesky per
  output).

Forecasts iterate the posterior mean from every start at once, fed the recorded actions. All
splits are fitted in one compiled program that maps over splits and outputs: on a CPU batching
the small Choleskies (vmap) was slower than running them one after the other, and a vmapped line
search runs every problem for the slowest one's trials. The 24 splits of one task (fit and
scoring to h = 25) took 50-80 s on the pendulum and 130-180 s on the cart-pole on 2 shared
cores. LAPACK runs through OpenBLAS: where the cores are oversubscribed set
``OPENBLAS_NUM_THREADS=1`` (a 400 x 400 Cholesky took 0.8 s with two threads on busy cores, 2 ms
with one; on a lightly loaded machine two threads were 1.3x faster).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from tinygp import GaussianProcess, kernels, transforms

from .. import forecast as _forecast
from ..config import require_x64
from ..data import Box, bounded, is_int
from ..optim import lbfgs_step

MEANS = ("linear", "constant", "delta")


class Hyper(NamedTuple):
    """Hyperparameters of one output: ``log_inv_scale (F,)`` (log inverse length scales),
    ``log_amp ()`` (log signal variance), ``log_noise ()`` (log noise variance). Batched:
    leading axes."""

    log_inv_scale: jax.Array
    log_amp: jax.Array
    log_noise: jax.Array


class Posterior(NamedTuple):
    """What a fitted split predicts with (leading ``D`` axis: one GP per output).

    ``loc, scale (F,)`` standardise ``v = [x, u]``; ``mean_w (D, F + 1)`` maps ``[z, 1]`` to the
    mean ``m(v)``; ``resid_scale (D,)``; ``X (P, F)`` the standardised training inputs;
    ``alpha (D, P)`` = ``(K_d + n_d I)^{-1}`` times the standardised residuals; ``hyper``
    (:class:`Hyper`, leading ``D``); ``low, high (D,)`` the range of the training observations."""

    loc: jax.Array
    scale: jax.Array
    mean_w: jax.Array
    resid_scale: jax.Array
    X: jax.Array
    alpha: jax.Array
    hyper: Hyper
    low: jax.Array
    high: jax.Array


# ---- the GP of one output ----------------------------------------------------------------------
def kernel(h: Hyper) -> kernels.Kernel:
    """ARD RBF kernel ``a exp(-|(z - z') * w|^2 / 2)``, ``w = exp(log_inv_scale)``: one length
    scale ``1 / w_j`` per input column."""
    return jnp.exp(h.log_amp) * transforms.Linear(jnp.exp(h.log_inv_scale), kernels.ExpSquared())


def gaussian_process(h: Hyper, X) -> GaussianProcess:
    """The tinygp prior on inputs ``X (P, F)``: zero mean, noise ``exp(log_noise)`` added to the
    diagonal."""
    return GaussianProcess(kernel(h), X, diag=jnp.exp(h.log_noise))


def log_marginal(h: Hyper, X, y) -> jax.Array:
    """``log p(y | X, h)``: ``X (P, F)``, ``y (P,)`` standardised residuals."""
    return gaussian_process(h, X).log_probability(y)


def cross_kernel(h: Hyper, Z1, Z2) -> jax.Array:
    """``kernel(h)(Z1, Z2)`` ``(B1, B2)`` through one matrix product (3x faster on a CPU than
    tinygp's pairwise evaluation; the same values to ~1e-13)."""
    w = jnp.exp(h.log_inv_scale)
    A, B = Z1 * w, Z2 * w
    d2 = jnp.sum(A**2, 1)[:, None] + jnp.sum(B**2, 1)[None, :] - 2 * A @ B.T
    return jnp.exp(h.log_amp - 0.5 * jnp.maximum(d2, 0.0))


def constrain(raw: Hyper, min_noise: float) -> Hyper:
    """Optimiser variables -> :class:`Hyper` with noise variance ``min_noise + exp(raw)``."""
    return raw._replace(log_noise=jnp.logaddexp(raw.log_noise, jnp.log(min_noise)))


def fit_hyper(X, y, steps: int, min_noise: float):
    """L-BFGS on ``-log_marginal / M`` from ``w = 1, a = 1, n = 0.1``; ``X (M, F)``, ``y (M,)``.
    Returns ``(Hyper, log_marginal / M before each iteration (steps,))``."""
    M, F = X.shape
    raw0 = Hyper(jnp.zeros(F), jnp.zeros(()), jnp.log(jnp.asarray(0.1)))
    loss = lambda raw: -log_marginal(constrain(raw, min_noise), X, y) / M  # noqa: E731
    opt, step = lbfgs_step(loss)
    (raw, _), hist = jax.lax.scan(step, (raw0, opt.init(raw0)), None, length=steps)
    return constrain(raw, min_noise), hist


def condition(h: Hyper, X, y) -> jax.Array:
    """``alpha = (K + n I)^{-1} y`` ``(P,)`` through tinygp's Cholesky; ``X (P, F)``, ``y (P,)``."""
    solver = gaussian_process(h, X).solver
    return solver.solve_triangular(solver.solve_triangular(y), transpose=True)


# ---- prediction ------------------------------------------------------------------------------
def posterior_mean(post: Posterior, x, u, chunk: int = 64) -> jax.Array:
    """One-step predictive mean of ``x_{t+1}``: ``x (B, D)``, ``u (B, U)`` -> ``(B, D)``.

    The ``(B, P)`` kernel rows are made ``chunk`` inputs at a time (a cache-sized block: 2.5x
    faster on a CPU than the whole ``(B, P)`` matrix at once)."""
    z = (jnp.concatenate([x, u], -1) - post.loc) / post.scale
    m = jnp.concatenate([z, jnp.ones_like(z[:, :1])], -1) @ post.mean_w.T
    B, F = z.shape
    blocks = jnp.pad(z, ((0, -B % chunk), (0, 0))).reshape(-1, chunk, F)
    f = jax.lax.map(lambda zb: jax.vmap(lambda h, a: cross_kernel(h, zb, post.X) @ a)(
        post.hyper, post.alpha), blocks)  # (B / chunk, D, chunk)
    return m + f.swapaxes(1, 2).reshape(-1, f.shape[1])[:B] * post.resid_scale


@partial(jax.jit, static_argnames=("horizon", "clip"))
def forecast_posterior(post: Posterior, obs, act, horizon: int,
                       clip: float | None = 1.0, bounds=None) -> jax.Array:
    """``(N, T, H, D)``: ``[n, t, h-1]`` applies the mean h times from ``obs[n, t]`` with the true
    ``act[n, t : t+h]``; NaN where ``t + h > T - 1``. All N*T starts at once. Every forecast
    state is clipped to the training observations' range widened by ``clip`` of it on each
    side (None: unbounded), and into ``bounds`` (None or a :class:`~hybrid_ppl.data.Box`), as the
    other models' forecasts."""
    N, T, D = obs.shape
    idx = jnp.clip(jnp.arange(T)[:, None] + jnp.arange(horizon)[None, :], 0, T - 1)  # (T, H)
    fut = act[:, idx].reshape(N * T, horizon, -1).swapaxes(0, 1)  # (H, N*T, U)

    def step(x, u):
        x = bounded(posterior_mean(post, x, u), post.low, post.high, clip, bounds)
        return x, x

    _, xs = jax.lax.scan(step, obs.reshape(N * T, D), fut)  # (H, N*T, D)
    pred = xs.swapaxes(0, 1).reshape(N, T, horizon, D)
    ok = jnp.arange(T)[:, None] + jnp.arange(1, horizon + 1)[None, :] <= T - 1
    return jnp.where(ok[None, :, :, None], pred, jnp.nan)


# ---- fitting ---------------------------------------------------------------------------------
def pairs(obs, act, box=None):
    """Training pairs of one dataset: ``V (N*(T-1), F)`` = ``[x_t, u_t]``, ``Y (N*(T-1), D)``
    the next observations (with a periodic ``box``, :class:`~hybrid_ppl.data.Box`: unwrapped,
    ``x_t`` plus the increment taken the short way round)."""
    V = jnp.concatenate([obs[:, :-1], act[:, :-1]], -1)
    Y = obs[:, 1:] if box is None else obs[:, :-1] + box.increment(obs[:, :-1], obs[:, 1:])
    return V.reshape(-1, V.shape[-1]), Y.reshape(-1, obs.shape[-1])


def mean_weights(Z, V, Y, loc, scale, mean: str) -> jax.Array:
    """Least-squares mean ``(D, F + 1)`` on ``[z, 1]``: ``Z, V (P, F)`` standardised and raw
    inputs (``v = z * scale + loc``), ``Y (P, D)``."""
    P, D = Y.shape
    F = Z.shape[1]
    if mean == "linear":
        return jnp.linalg.lstsq(jnp.concatenate([Z, jnp.ones((P, 1))], -1), Y)[0].T
    if mean == "constant":
        return jnp.zeros((D, F + 1)).at[:, -1].set(Y.mean(0))
    c = loc[:D] + (Y - V[:, :D]).mean(0)  # delta: x_t = z[:D] scale[:D] + loc[:D], + mean change
    return jnp.concatenate([jnp.eye(D, F) * scale[None, :], c[:, None]], -1)


def _prepare(V, Y, mean: str):
    """Standardisation, mean weights and standardised residuals ``(P, D)`` of one split."""
    loc, scale = V.mean(0), V.std(0)
    scale = jnp.where(scale > 1e-12, scale, 1.0)
    Z = (V - loc) / scale
    W = mean_weights(Z, V, Y, loc, scale, mean)
    R = Y - jnp.concatenate([Z, jnp.ones_like(Z[:, :1])], -1) @ W.T
    rs = R.std(0)
    rs = jnp.where(rs > 1e-12, rs, 1.0)
    return loc, scale, Z, W, rs, R / rs


@partial(jax.jit, static_argnames=("mean", "steps", "min_noise"))
def fit_posteriors(V, Y, subset, mean: str, steps: int, min_noise: float):
    """Fit every split: ``V (S, P, F)``, ``Y (S, P, D)``, ``subset (M,)`` the pairs the
    hyperparameters see. Returns (:class:`Posterior` with leading S, history ``(S, D, steps)``)."""
    loc, scale, Z, W, rs, Rs = jax.vmap(lambda v, y: _prepare(v, y, mean))(V, Y)
    S, D, M = Rs.shape[0], Rs.shape[2], subset.shape[0]
    Zm = jnp.broadcast_to(Z[:, None, subset], (S, D, M, Z.shape[2])).reshape(S * D, M, -1)
    Rm = Rs[:, subset].swapaxes(1, 2).reshape(S * D, M)
    hyper, hist = jax.lax.map(lambda a: fit_hyper(*a, steps, min_noise), (Zm, Rm))
    hyper, hist = jax.tree.map(lambda a: a.reshape((S, D) + a.shape[1:]), (hyper, hist))
    alpha = jax.lax.map(lambda a: jax.vmap(condition, (0, None, 1))(*a), (hyper, Z, Rs))
    D_ = Y.shape[-1]
    low = jnp.minimum(V[..., :D_].min(1), Y.min(1))
    high = jnp.maximum(V[..., :D_].max(1), Y.max(1))
    return Posterior(loc, scale, W, rs, Z, alpha, hyper, low, high), hist


# ---- public API ------------------------------------------------------------------------------
def _check_array(x, name: str, ndim: int) -> np.ndarray:
    arr = np.asarray(x, dtype=np.float64)
    if arr.ndim != ndim:
        raise ValueError(f"{name}: expected a {ndim}-d array, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: contains NaN or Inf")
    return arr


def _check_pair(obs, act, prefix: str = "", dims=None):
    """Validated ``(obs (N, T, D), act (N, T, U))``; ``dims``: the required ``(D, U)``."""
    obs = _check_array(obs, f"{prefix}obs", 3)
    act = _check_array(act, f"{prefix}act", 3)
    if act.shape[:2] != obs.shape[:2]:
        raise ValueError(f"{prefix}act: shape {act.shape} does not match obs {obs.shape} in "
                         "(N, T)")
    if obs.shape[1] < 2:
        raise ValueError(f"{prefix}obs: need at least 2 time steps, got shape {obs.shape}")
    if dims is not None and (obs.shape[2], act.shape[2]) != tuple(dims):
        raise ValueError(f"{prefix}obs, act: expected D={dims[0]} and U={dims[1]} columns, got "
                         f"{obs.shape[2]} and {act.shape[2]}")
    return obs, act


@dataclass(frozen=True)
class GP:
    """Exact GP baseline (see the module docstring for the model and the rules).

    Attributes:
        subset: pairs ``M`` the hyperparameters are fitted on (all pairs when there are fewer).
        steps: L-BFGS iterations (the log marginal per pair moved < 1e-3 in the last one in our
            runs).
        mean: ``"linear"``, ``"constant"`` or ``"delta"``: the fixed mean the GP corrects.
        min_noise: smallest noise variance, a fraction of the residual variance.
        clip_margin: forecast states stay in the training range widened by this fraction of it
            on each side (None: unbounded), as every model's forecasts in this library.
    """

    subset: int = 400
    steps: int = 20
    mean: str = "linear"
    min_noise: float = 0.03
    clip_margin: float | None = 1.0

    def __post_init__(self):
        if not is_int(self.subset, 2):
            raise ValueError(f"subset: expected an integer >= 2, got {self.subset!r}")
        if not is_int(self.steps, 1):
            raise ValueError(f"steps: expected an integer >= 1, got {self.steps!r}")
        if self.mean not in MEANS:
            raise ValueError(f"mean: expected one of {MEANS}, got {self.mean!r}")
        if not (isinstance(self.min_noise, (int, float)) and not isinstance(self.min_noise, bool)
                and self.min_noise > 0):
            raise ValueError(f"min_noise: expected a positive number, got {self.min_noise!r}")
        m = self.clip_margin
        if m is not None and not (isinstance(m, (int, float)) and not isinstance(m, bool)
                                  and np.isfinite(m) and m >= 0):
            raise ValueError(f"clip_margin: expected None or a finite number >= 0, got {m!r}")

    def fit_many(self, datasets, seed: int = 0, bounds=None) -> list[FittedGP]:
        """Fit every ``(obs (N, T, D), act (N, T, U))`` of ``datasets`` (all of one shape) in one
        compiled program. The hyperparameter subset depends on ``seed`` and the shapes only, so
        a split's fit does not depend on the other splits. ``bounds``: None or the box known
        about the system, ``(low (D,), high (D,)[, periodic (D,)])``: a periodic column's
        targets are unwrapped (:func:`pairs`), and the fits forecast inside the box unless told
        another."""
        require_x64()
        if not isinstance(datasets, (list, tuple)) or not datasets:
            raise ValueError("datasets: expected a non-empty list of (obs, act) pairs")
        if not is_int(seed, 0):
            raise ValueError(f"seed: expected a non-negative integer, got {seed!r}")
        checked = []
        for i, pair in enumerate(datasets):
            if not isinstance(pair, (list, tuple)) or len(pair) != 2:
                raise ValueError(f"datasets[{i}]: expected an (obs, act) pair")
            obs, act = _check_pair(*pair, prefix=f"datasets[{i}].")
            if checked and (obs.shape, act.shape) != (checked[0][0].shape, checked[0][1].shape):
                raise ValueError(f"datasets[{i}]: shapes {obs.shape}, {act.shape} differ from "
                                 f"datasets[0]'s {checked[0][0].shape}, {checked[0][1].shape}")
            checked.append((obs, act))
        box = _forecast.check_bounds(bounds, checked[0][0].shape[-1])
        V, Y = jax.vmap(pairs, (0, 0, None))(
            jnp.asarray(np.stack([o for o, _ in checked])),
            jnp.asarray(np.stack([a for _, a in checked])),
            None if box is None or box.periodic is None else box)
        P = V.shape[1]
        sub = (np.sort(np.random.default_rng(seed).choice(P, self.subset, replace=False))
               if self.subset < P else np.arange(P))
        post, hist = fit_posteriors(V, Y, jnp.asarray(sub), self.mean, self.steps,
                                    float(self.min_noise))
        hist = np.asarray(hist)
        return [FittedGP(self, jax.tree.map(lambda a, i=i: a[i], post), hist[i], box)
                for i in range(len(checked))]

    def fit(self, obs, act, seed: int = 0, bounds=None) -> FittedGP:
        """One dataset: ``fit_many([(obs, act)], seed, bounds)[0]``."""
        return self.fit_many([(obs, act)], seed, bounds)[0]


@dataclass(frozen=True)
class FittedGP:
    """A fitted split: ``spec`` (:class:`GP`), ``posterior`` (:class:`Posterior`), ``history``
    ``(D, steps)`` the subset's log marginal likelihood per pair along L-BFGS, ``bounds`` the
    box it was fitted with (or None: its forecasts' default)."""

    spec: GP
    posterior: Posterior
    history: np.ndarray
    bounds: Box | None = None

    @property
    def obs_dim(self) -> int:
        return int(self.posterior.alpha.shape[0])

    @property
    def act_dim(self) -> int:
        return int(self.posterior.X.shape[1]) - self.obs_dim

    @property
    def num_points(self) -> int:
        """Training pairs ``P`` the posterior conditions on; it stores ``X (P, F)`` and
        ``alpha (D, P)``, ``P (F + D)`` numbers not counted in :attr:`num_params`."""
        return int(self.posterior.X.shape[0])

    @property
    def num_params(self) -> int:
        """Fitted numbers besides the stored data: per output ``F`` length scales, the signal
        and the noise variance (``F + 2`` hyperparameters), plus the least-squares mean
        (``F + 1`` weights for ``"linear"``, 1 for ``"constant"`` / ``"delta"``). The input and
        residual scales (data statistics) and the training pairs (:attr:`num_points`) are not
        counted."""
        D, F = self.obs_dim, self.obs_dim + self.act_dim
        return D * (F + 2 + (F + 1 if self.spec.mean == "linear" else 1))

    def hyperparameters(self) -> dict:
        """Per output: ``length_scale (D, F)`` (of the standardised inputs), ``signal_var (D,)``
        and ``noise_var (D,)`` (fractions of the residual variance)."""
        h = self.posterior.hyper
        return {"length_scale": np.exp(-np.asarray(h.log_inv_scale)),
                "signal_var": np.exp(np.asarray(h.log_amp)),
                "noise_var": np.exp(np.asarray(h.log_noise))}

    def predict(self, x, u) -> np.ndarray:
        """One-step posterior mean of ``x_{t+1}``: ``x (B, D)``, ``u (B, U)`` -> ``(B, D)``
        (fitted with a periodic box: a periodic column's is ``x_t`` plus the increment, not yet
        wrapped; :meth:`forecast` wraps it)."""
        require_x64()
        x, u = _check_array(x, "x", 2), _check_array(u, "u", 2)
        if x.shape[1] != self.obs_dim or u.shape != (x.shape[0], self.act_dim):
            raise ValueError(f"x, u: expected shapes (B, {self.obs_dim}) and (B, {self.act_dim}),"
                             f" got {x.shape} and {u.shape}")
        return np.asarray(_posterior_mean(self.posterior, jnp.asarray(x), jnp.asarray(u)))

    def forecast(self, obs, act, horizon: int = 1, bounds=None) -> np.ndarray:
        """``(N, T, H, D)``; ``[n, t, h-1]`` predicts ``x_{t+h}`` from ``obs[n, t]`` fed the
        true ``act[n, t : t+h]``; NaN where ``t + h > T - 1``. ``bounds``: None (the fit's own,
        :attr:`bounds`) or ``(low (D,), high (D,)[, periodic (D,)])``, a box every forecast state
        is kept in besides the training range (as :meth:`hybrid_ppl.FitResult.forecast`)."""
        require_x64()
        obs, act = _check_pair(obs, act, dims=(self.obs_dim, self.act_dim))
        if not is_int(horizon, 1):
            raise ValueError(f"horizon: expected an integer >= 1, got {horizon!r}")
        if horizon > obs.shape[1] - 1:
            raise ValueError(f"horizon: {horizon} steps ahead leaves no forecast target in "
                             f"sequences of {obs.shape[1]} steps")
        bounds = self.bounds if bounds is None else _forecast.check_bounds(bounds, self.obs_dim)
        m = self.spec.clip_margin
        return np.asarray(forecast_posterior(self.posterior, jnp.asarray(obs), jnp.asarray(act),
                                             int(horizon), None if m is None else float(m),
                                             bounds))

    def nmse(self, obs, act, horizons=(1,), bounds=None) -> dict:
        """Protocol NMSE averaged over sequences, ``{h: value}`` (as
        :meth:`hybrid_ppl.FitResult.nmse`, every start from t = 0)."""
        horizons = list(np.atleast_1d(np.asarray(horizons, dtype=object)))
        if not horizons or not all(is_int(h, 1) for h in horizons):
            raise ValueError(f"horizons: expected positive integers, got {horizons!r}")
        horizons = [int(h) for h in horizons]
        pred = self.forecast(obs, act, max(horizons), bounds)
        obs = np.asarray(obs, dtype=np.float64)
        per_seq = _forecast.nmse(obs, pred, np.full(obs.shape[0], obs.shape[1]), horizons,
                                 first_start=0)
        return dict(zip(horizons, np.nanmean(per_seq, 0).tolist(), strict=True))


_posterior_mean = jax.jit(posterior_mean)
