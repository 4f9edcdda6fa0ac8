"""Posterior predictive h-step forecasts: sampled trajectories, quantile bands, their coverage.

From every start t of every sequence, under every parameter draw theta: filter the regime
belief ``p(z_t | x_{0:t}, u_{0:t-1}, theta)`` on the observed prefix (the library's filter on
the model's potentials, as :mod:`hybrid_ppl.forecast` does), then sample H steps from the
generative model feeding the *recorded* future actions ``u_t, ..., u_{t+H-1}``: ``z_t`` from
the belief, ``z_{t+1} ~ p(z_{t+1} | z_t, x_t, u_t)``, ``x_{t+1} ~ N(W_{z_{t+1}} X_{t+1},
Lambda_{z_{t+1}})``, and so on, each sampled state feeding the next step's features and
transition inputs. Mixed over posterior draws these are samples of the posterior predictive
``p(x_{t+1:t+H} | x_{0:t}, u_{0:t+H-1}, data)``; with one draw (a point estimate) they are the
plug-in predictive, so the two can be compared on the same footing.

:func:`forecast_draws` returns the samples ``(S, N, T, H, D)``, :func:`forecast_bands` their
quantiles and :func:`coverage` the fraction of true futures inside a band per horizon.
Everything is vmapped over samples, sequences and starts, scanned over the horizon and mapped
(sequentially, to bound memory) over draws; one program is compiled per spec, data shape,
horizon, number of draws and samples per draw.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from . import inference
from .components import AutoRegressive
from .data import Standardization, is_int
from .fit.result import FitResult
from .forecast import check_clip
from .model import RARHMM, Design, compiled_design, lagged

DEFAULT_TRAJECTORIES = 1000  # per start, when num_samples_per_draw is not given


def forecast_draws(model, obs, act=None, *, horizon: int = 1, draws=None,
                   num_samples_per_draw: int | None = None, num_draws: int | None = None,
                   seed: int = 0, lengths=None, input_stats=None,
                   clip: float | None = 1.0) -> np.ndarray:
    """Sampled h-step forecasts ``(S, N, T, H, D)``: ``[s, n, t, h-1]`` is a draw of ``x_{t+h}``
    given ``x_{0:t}`` and the recorded actions (NaN where t < lags-1 or ``t+h`` is past the end
    of sequence n, as :meth:`FitResult.forecast`).

    Args:
        model: a :class:`FitResult` (its spec and input standardisation; its params are the
            draws when ``draws`` is None) or a :class:`RARHMM` spec (``draws`` required).
        obs, act, lengths: the sequences to forecast (as :meth:`RARHMM.batch` takes them; a
            Dataset too).
        horizon: H >= 1 steps ahead.
        draws: None (the point estimate of ``model``), a FitResult (its params: chain = draw =
            1), an ArviZ ``DataTree`` from :func:`~hybrid_ppl.fit.fit_nuts` or
            :meth:`FitResult.to_arviz`, or ``{site: (chain, draw, ...)}`` (NumPyro site names).
            Forecasts are label-invariant, so relabelled or not does not matter.
        num_samples_per_draw: trajectories per draw and start (default: about 1000 in all,
            ``ceil(1000 / draws)``). ``S = draws x num_samples_per_draw``, draw-major.
        num_draws: use this many draws, evenly spaced over the flattened (chain, draw) axes
            (default: all).
        seed: the random seed (the same seed and inputs give the same samples).
        input_stats: the transition inputs' :class:`~hybrid_ppl.data.Standardization`
            (default: the FitResult's; for a bare spec, the given data's own, as
            ``spec.model`` uses: pass the training data's to forecast held-out data).
        clip: every sampled state stays in the training range widened by this fraction of it
            (as :mod:`hybrid_ppl.forecast`; None: unbounded). A FitResult without a recorded
            range (``input_stats=None``) is never clipped.
    """
    spec, stats, point = _model(model)
    if input_stats is not None:
        stats = _stats(spec, input_stats)
    draws = _draws(spec, point if draws is None else draws)
    total = int(next(iter(draws.values())).shape[0])
    if num_draws is not None:
        if not is_int(num_draws, 1) or num_draws > total:
            raise ValueError(f"num_draws: expected an integer in 1..{total} (the draws "
                             f"available), got {num_draws!r}")
        keep = np.unique(np.linspace(0, total - 1, int(num_draws)).round().astype(int))
        draws = {k: v[keep] for k, v in draws.items()}
        total = keep.size
    if num_samples_per_draw is None:
        num_samples_per_draw = max(1, math.ceil(DEFAULT_TRAJECTORIES / total))
    if not is_int(num_samples_per_draw, 1):
        raise ValueError(f"num_samples_per_draw: expected an integer >= 1, got "
                         f"{num_samples_per_draw!r}")
    if not is_int(seed, 0):
        raise ValueError(f"seed: expected an integer >= 0, got {seed!r}")
    clip = check_clip(clip)
    d = compiled_design(spec)(spec.batch(obs, act, lengths), stats)
    _check_horizon(spec, d, horizon)
    out = _sample_design(spec, {k: jnp.asarray(v) for k, v in draws.items()}, d,
                         jax.random.key(seed), int(horizon), int(num_samples_per_draw),
                         clip)
    out = np.asarray(out)
    return out.reshape((-1,) + out.shape[2:])


def forecast_bands(samples, quantiles=(0.05, 0.5, 0.95)) -> np.ndarray:
    """Quantiles over the sample axis: ``samples (S, N, T, H, D)`` -> ``(Q, N, T, H, D)`` (NaN
    where the forecast is undefined). ``quantiles``: increasing, in [0, 1]; :func:`coverage`
    reads the first and last as the band."""
    samples = np.asarray(samples, dtype=float)
    if samples.ndim != 5 or samples.shape[0] < 2:
        raise ValueError(f"samples: expected (S, N, T, H, D) with S >= 2 (forecast_draws), got "
                         f"shape {samples.shape}")
    q = np.asarray(quantiles, dtype=float)
    if q.ndim != 1 or q.size < 1 or not np.all((q >= 0) & (q <= 1)) or np.any(np.diff(q) <= 0):
        raise ValueError(f"quantiles: expected increasing numbers in [0, 1], got {quantiles!r}")
    return np.quantile(samples, q, axis=0)


def coverage(bands, obs, lengths=None, *, per_dim: bool = False) -> np.ndarray:
    """Fraction of true futures inside the band, per horizon: ``(H,)`` (``(H, D)`` with
    ``per_dim``).

    ``bands (Q, N, T, H, D)`` (:func:`forecast_bands`; the band is ``[bands[0], bands[-1]]``, of
    nominal level ``quantiles[-1] - quantiles[0]``), ``obs`` the sequences they forecast
    (``(N, T, D)``, a list of ``(T_n, D)`` or a Dataset; ``lengths`` for a padded batch).
    ``[n, t, h-1]`` is scored against ``x_{t+h}``; targets past a sequence's end and undefined
    bands (NaN) are left out. NaN where a horizon has no target.
    """
    bands = np.asarray(bands, dtype=float)
    if bands.ndim != 5 or bands.shape[0] < 2:
        raise ValueError(f"bands: expected (Q, N, T, H, D) with Q >= 2 (forecast_bands), got "
                         f"shape {bands.shape}")
    _, N, T, H, D = bands.shape
    y = _padded_targets(obs, lengths, N, T, D)  # (N, T, D), NaN past the ends
    idx = np.arange(T)[:, None] + np.arange(1, H + 1)[None, :]  # (T, H)
    y = np.concatenate([y, np.full((N, H, D), np.nan)], 1)[:, idx]  # (N, T, H, D)
    lo, hi = bands[0], bands[-1]
    valid = np.isfinite(lo) & np.isfinite(hi) & np.isfinite(y)
    inside = valid & (lo <= y) & (y <= hi)
    axes = (0, 1) if per_dim else (0, 1, 3)
    n = valid.sum(axes)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(n > 0, inside.sum(axes) / np.maximum(n, 1), np.nan)


# ---- the compiled sampler ----------------------------------------------------------------------
@partial(jax.jit, static_argnames=("spec", "horizon", "num_samples", "clip"))
def _sample_design(spec: RARHMM, draws: dict, d: Design, key, horizon: int, num_samples: int,
                   clip):
    """``draws {site: (M, ...)}`` -> ``(M, S, N, T, H, D)`` (NaN where undefined).

    Per draw, all ``S x N x T`` trajectories step together through a scan over the horizon, so
    the random numbers of a step are one flat draw for all of them (memory: one step's, not
    the horizon's; a key split per trajectory compiled for 8 s on 2 cores, a 5-d draw 5-7 s,
    a flat one 0.3 s). Regimes are drawn by Gumbel-max on the log probabilities."""
    N, T, D = d.obs.shape
    K, L, H, S = spec.num_states, spec.dynamics.lags, horizon, num_samples
    hist = lagged(d.obs, L, 0)  # (N, T, L, D): x_t, ..., x_{t-L+1}
    idx = jnp.clip(jnp.arange(T)[:, None] + jnp.arange(H)[None, :], 0, T - 1)  # (T, H)
    fut = jnp.moveaxis(d.act[:, idx], 2, 0)  # (H, N, T, U): the action of step h, per start
    each = lambda f: jax.vmap(jax.vmap(jax.vmap(f)))  # noqa: E731  over (S, N, T)

    def one_draw(args):
        params, k = args
        log_pi0, log_trans, log_lik = spec.potentials(params, d)
        log_filt = inference.filter_batch_kernel(log_pi0, log_trans, log_lik,
                                                 d.lengths).log_filtered  # (N, T, K)
        chol = jnp.linalg.cholesky(spec.dynamics.covariance(params))  # (K, D, D)

        def move(h, z, u, g, e):  # one trajectory: hist (L, D), regime, u (U,), noise
            row = spec.transitions.log_trans(params, spec.trans_input(h[0], u, d.input_stats))[z]
            z = jnp.argmax(row + g)
            x = spec.dyn_mean(params, h, u)[z] + chol[z] @ e
            x = spec.keep_near(x, d.input_stats, clip)
            return jnp.concatenate([x[None], h[:-1]]), z, x

        def step(carry, inp):
            h, z = carry
            u, k = inp
            k_z, k_x = jax.random.split(k)
            h, z, x = each(move)(h, z, jnp.broadcast_to(u, (S,) + u.shape),
                                 _flat(jax.random.gumbel, k_z, (S, N, T, K)),
                                 _flat(jax.random.normal, k_x, (S, N, T, D)))
            return (h, z), x

        k0, k_steps = jax.random.split(k)
        z0 = jnp.argmax(log_filt + _flat(jax.random.gumbel, k0, (S, N, T, K)), -1)
        h0 = jnp.broadcast_to(hist, (S,) + hist.shape)
        _, xs = jax.lax.scan(step, (h0, z0), (fut, jax.random.split(k_steps, H)))
        return jnp.moveaxis(xs, 0, 3)  # (S, N, T, H, D)

    M = jax.tree.leaves(draws)[0].shape[0]
    out = jax.lax.map(one_draw, (draws, jax.random.split(key, M)))
    t = jnp.arange(T)[:, None]
    ok = (t >= L - 1) & (t + 1 + jnp.arange(H)[None, :] <= d.lengths[:, None, None] - 1)
    return jnp.where(ok[..., None], out, jnp.nan)


def _flat(sampler, key, shape):
    """``sampler(key, shape)`` drawn flat and reshaped (XLA on the CPU compiles a flat draw
    in a fraction of the time of a multi-dimensional one)."""
    return sampler(key, (math.prod(shape),)).reshape(shape)


# ---- validation --------------------------------------------------------------------------------
def _model(model):
    """``(spec, input_stats or None, point params or None)``."""
    if isinstance(model, FitResult):
        spec, stats, point = model.spec, model.input_stats, model
    elif isinstance(model, RARHMM):
        spec, stats, point = model, None, None
    else:
        raise ValueError(f"model: expected a FitResult or an RARHMM spec, got "
                         f"{type(model).__name__}")
    if type(spec.dynamics).distribution is not AutoRegressive.distribution:
        raise ValueError(f"model: forecast_draws adds Gaussian dynamics noise, and "
                         f"{type(spec.dynamics).__name__} has its own noise law; draw its "
                         "futures with FitResult.sample or Predictive(spec.model)")
    return spec, stats, point


def _stats(spec: RARHMM, input_stats) -> Standardization:
    P = spec.obs_dim + spec.act_dim
    try:
        stats = Standardization(*(jnp.asarray(x, float) for x in input_stats))
    except TypeError as e:
        raise ValueError(f"input_stats: expected a Standardization (loc, scale, low, high), "
                         f"got {type(input_stats).__name__}") from e
    if any(x.shape != (P,) for x in stats):
        raise ValueError(f"input_stats: expected four arrays of shape ({P},), got "
                         f"{[tuple(x.shape) for x in stats]}")
    return stats


def _draws(spec: RARHMM, draws) -> dict:
    """``{site: (M, ...)}`` (chain and draw flattened), checked against ``spec``."""
    if draws is None:
        raise ValueError("draws: a bare spec needs draws (a DataTree, a FitResult or a dict "
                         "{site: (chain, draw, ...)})")
    if isinstance(draws, FitResult):
        draws = {k: np.asarray(v)[None, None] for k, v in draws.params.items()}
    elif hasattr(draws, "attrs") and "sites" in getattr(draws, "attrs", {}):
        try:
            post = draws["posterior"]
        except KeyError as e:
            raise ValueError("draws: the DataTree has no posterior group") from e
        names = json.loads(draws.attrs["sites"])  # DataTree variable -> site
        draws = {site: np.asarray(post[var].values) for var, site in names.items()}
    elif not isinstance(draws, Mapping):
        raise ValueError(f"draws: expected None, a FitResult, a DataTree from fit_nuts / "
                         f"to_arviz or a dict {{site: (chain, draw, ...)}}, got "
                         f"{type(draws).__name__}")
    want = {k: tuple(v.shape) for k, v in
            jax.eval_shape(spec.init_params, jax.random.key(0)).items()}
    got = {k: np.asarray(v, dtype=float) for k, v in draws.items()}
    if set(got) != set(want):
        raise ValueError(f"draws: its sites do not match the spec's (missing "
                         f"{sorted(set(want) - set(got))}, unexpected "
                         f"{sorted(set(got) - set(want))})")
    lead = {v.shape[:2] for v in got.values()}
    bad = [k for k, v in got.items() if v.ndim < 2 or v.shape[2:] != want[k]]
    if bad or len(lead) != 1:
        k = (bad or sorted(got))[0]
        raise ValueError(f"draws: expected every site as (chain, draw) + its shape, got "
                         f"{k!r} of shape {got[k].shape} (per draw {want[k]})")
    if not all(np.all(np.isfinite(v)) for v in got.values()):
        raise ValueError("draws: contain NaN or Inf")
    return {k: v.reshape((-1,) + want[k]) for k, v in got.items()}


def _check_horizon(spec: RARHMM, d: Design, horizon):
    if not is_int(horizon, 1):
        raise ValueError(f"horizon: expected an integer >= 1, got {horizon!r}")
    first = spec.dynamics.lags - 1
    longest = int(np.max(np.asarray(d.lengths)))
    if horizon > longest - 1 - first:
        raise ValueError(f"horizon: {horizon} steps ahead leaves no forecast target in "
                         f"sequences of at most {longest} steps (lags {spec.dynamics.lags})")


def _padded_targets(obs, lengths, N, T, D) -> np.ndarray:
    """obs as ``(N, T, D)`` float with NaN past each sequence's end."""
    if hasattr(obs, "obs") and hasattr(obs, "act"):
        obs = obs.obs
    seqs = list(obs) if isinstance(obs, (list, tuple)) else None
    if seqs is None:
        arr = np.asarray(obs, dtype=float)
        if arr.ndim == 2:
            arr = arr[None]
        if arr.ndim != 3:
            raise ValueError(f"obs: expected (N, T, D) or a list of (T_n, D), got shape "
                             f"{arr.shape}")
        seqs = list(arr)
    seqs = [np.asarray(s, dtype=float) for s in seqs]
    if len(seqs) != N or any(s.ndim != 2 or s.shape[1] != D or len(s) > T for s in seqs):
        raise ValueError(f"obs: expected {N} sequences of at most {T} steps of dimension {D} "
                         f"(the bands' N, T, D), got {[s.shape for s in seqs]}")
    y = np.full((N, T, D), np.nan)
    for n, s in enumerate(seqs):
        y[n, :len(s)] = s
    if lengths is not None:
        lens = np.asarray(lengths)
        if lens.shape != (N,) or not np.issubdtype(lens.dtype, np.integer) or np.any(lens > T):
            raise ValueError(f"lengths: expected {N} integer lengths <= {T}, got {lengths!r}")
        y[np.arange(T)[None, :] >= lens[:, None]] = np.nan
    return y


__all__ = ["coverage", "forecast_bands", "forecast_draws"]
