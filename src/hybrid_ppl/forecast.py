"""h-step forecasts from a filtered belief, and the protocol's NMSE.

From every start t of every sequence: take the filtered belief ``p(z_t | x_{0:t}, u_{0:t-1})``,
then roll forward H steps feeding the *recorded* future actions ``u_t, ..., u_{t+H-1}``:

* ``mode`` (the paper's metric): the most likely regime at t, then at every step the most likely
  next regime under the learned transitions, and the mean of its linear dynamics.
* ``mean``: propagate the regime belief with the transitions and predict the belief-weighted mean.

Every forecast state is clipped to the training data's range widened by ``clip`` (1.0) times its
width on each side (:meth:`hybrid_ppl.data.Standardization.bound`; ``clip=None`` leaves it
unbounded): a regime with unstable dynamics, entered where the data ran out, otherwise drives a
mode rollout to 1e15 and one such forecast dominates every mean over fits. The margin is wide
because test states legitimately leave the training range (cart-pole: by up to 0.4 of its width
in the study's data; a 10 % margin cut those and made one-step forecasts 10x worse). The
environments clip their own states, and a forecast inside the range is unchanged.

``bounds=(low, high)`` (each ``(D,)``) clips every forecast state, in addition, to a box known
about the system, such as its state limits (:func:`hybrid_ppl.envs.limits`). A velocity that
saturates at a limit is then forecast to saturate there too, where a rollout would otherwise run
past it; the training range cannot stand in for it, since a dataset that never reached a limit
would cut legitimate states (``benchmarks/bench_bounds.py``). A box's periodic columns
(``(low, high, periodic)``, :class:`~hybrid_ppl.data.Box`) are wrapped into ``[low, high)``
instead: a forecast angle that passes ``pi`` comes back at ``-pi``, as the observation does.

Everything is vmapped over sequences and start indices and scanned over the horizon.
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from . import inference
from .data import Box, is_int, is_real
from .model import RARHMM, Design, lagged


def check_clip(clip) -> float | None:
    """``clip`` validated (None or a finite number >= 0), as a float for the compiled programs."""
    if clip is not None and not (is_real(clip) and clip >= 0):
        raise ValueError(f"clip: expected None or a finite number >= 0, got {clip!r}")
    return None if clip is None else float(clip)


def check_bounds(bounds, dim: int) -> Box | None:
    """``bounds`` validated: None, ``(low, high)`` or ``(low, high, periodic)`` (a
    :class:`~hybrid_ppl.data.Box`, e.g. :func:`hybrid_ppl.envs.limits`), each ``(dim,)``;
    ``low <= high``, no NaN (±inf allowed except in a periodic column, which needs
    ``low < high``); returned as a :class:`~hybrid_ppl.data.Box` of arrays (``periodic`` None
    where no column is, so that a plain box compiles to a plain clip)."""
    if bounds is None:
        return None
    try:
        parts = [np.asarray(b) for b in bounds]
        if len(parts) not in (2, 3):
            raise TypeError
        low, high = (np.asarray(b, dtype=float) for b in parts[:2])
        periodic = parts[2] if len(parts) == 3 else np.zeros(low.shape, bool)
    except (TypeError, ValueError):
        raise ValueError(f"bounds: expected None, (low, high) or (low, high, periodic) of "
                         f"({dim},) arrays, got {bounds!r}") from None
    if not all(b.shape == (dim,) for b in (low, high, periodic)):
        raise ValueError(f"bounds: expected (low, high[, periodic]) of shape ({dim},) each (the "
                         f"observation dimension), got {[np.shape(b) for b in bounds]}")
    if periodic.dtype != bool:
        raise ValueError(f"bounds: periodic must be a boolean array, got dtype {periodic.dtype}")
    if np.isnan(low).any() or np.isnan(high).any() or np.any(low > high):
        raise ValueError(f"bounds: expected low <= high and no NaN, got {low} and {high}")
    if not np.all(np.isfinite(low[periodic]) & np.isfinite(high[periodic])
                  & (low[periodic] < high[periodic])):
        raise ValueError(f"bounds: a periodic column needs finite low < high, got {low} and "
                         f"{high} with periodic {periodic}")
    return Box(jnp.asarray(low), jnp.asarray(high),
               jnp.asarray(periodic) if periodic.any() else None)


def _rollout(spec: RARHMM, params, input_stats, hist, log_belief, future_act, mode: str,
             clip: float | None, bounds=None):
    """One start. hist (L, D) newest first, as observed, log_belief (K,), future_act (H, U) ->
    (H, D); each step is :meth:`RARHMM.step` (its noise covariance unused; it reads the
    window's angles on the circle)."""

    def step(carry, u):
        hist, z, b = carry
        log_T, means, _ = spec.step(params, hist, u, input_stats)  # (K, K), (K, D)
        if mode == "mode":
            z = jnp.argmax(log_T[z])
            x = means[z]
        else:
            b = b @ jnp.exp(log_T)
            x = b @ means
        x = spec.keep_near(x, input_stats, clip)
        x = x if bounds is None else bounds.apply(x)
        return (jnp.concatenate([x[None], hist[:-1]]), z, b), x

    z0 = jnp.argmax(log_belief)
    _, xs = jax.lax.scan(step, (hist, z0, jnp.exp(log_belief)), future_act)
    return xs


@partial(jax.jit, static_argnames=("spec", "horizon", "mode", "clip"))
def forecast_design(spec: RARHMM, params, d: Design, horizon: int, mode: str = "mode",
                    clip: float | None = 1.0, bounds=None):
    """Forecasts ``(N, T, H, D)``: ``[n, t, h-1]`` predicts ``x_{t+h}`` from start t
    (``bounds``: None or a :class:`~hybrid_ppl.data.Box`, see :func:`check_bounds`).

    Entries whose start precedes the first conditionable step (t < L-1) or whose target lies
    past the sequence end are NaN.
    """
    N, T, D = d.obs.shape
    L, H = spec.dynamics.lags, horizon
    log_pi0, log_trans, log_lik = spec.potentials(params, d)
    log_filt = inference.filter_batch_kernel(log_pi0, log_trans, log_lik, d.lengths).log_filtered
    hist = lagged(d.obs, L, 0)  # (N, T, L, D): x_t, ..., x_{t-L+1}
    idx = jnp.clip(jnp.arange(T)[:, None] + jnp.arange(H)[None, :], 0, T - 1)  # (T, H)
    fut = d.act[:, idx]  # (N, T, H, U)
    roll = jax.vmap(jax.vmap(lambda h, b, u: _rollout(spec, params, d.input_stats, h, b, u,
                                                      mode, clip, bounds)))
    pred = roll(hist, log_filt, fut)
    t = jnp.arange(T)[:, None]
    ok = (t >= L - 1) & (t + 1 + jnp.arange(H)[None, :] <= d.lengths[:, None, None] - 1)
    return jnp.where(ok[..., None], pred, jnp.nan)


def check_horizons(horizons) -> list[int]:
    """``horizons`` as a list of positive ints, or a ValueError naming it."""
    horizons = list(np.atleast_1d(np.asarray(horizons, dtype=object)))
    if not horizons or not all(is_int(h, 1) for h in horizons):
        raise ValueError(f"horizons: expected positive integers, got {horizons!r}")
    return [int(h) for h in horizons]


def mean_nmse(obs, pred, lengths, horizons, first_start: int) -> dict:
    """:func:`nmse` averaged over sequences: ``{h: value}``."""
    per_seq = nmse(obs, pred, np.asarray(lengths), horizons, first_start)
    return dict(zip(horizons, np.nanmean(per_seq, 0).tolist(), strict=True))


def nmse(obs, pred, lengths, horizons, first_start: int):
    """Protocol NMSE per sequence and horizon: ``(N, len(horizons))``.

    ``sum_d sum_t (y - yhat)^2 / sum_d sum_t (y - mean_t y)^2`` over the forecast targets
    ``y = x_{t+h}``, ``t = first_start .. len-1-h``.
    """
    obs, pred = np.asarray(obs), np.asarray(pred)
    out = np.full((obs.shape[0], len(horizons)), np.nan)
    for n in range(obs.shape[0]):
        T = int(lengths[n])
        for j, h in enumerate(horizons):
            starts = np.arange(first_start, T - h)
            if starts.size == 0:
                continue
            y, yhat = obs[n, starts + h], pred[n, starts, h - 1]
            spread = np.sum((y - y.mean(0)) ** 2)
            if spread == 0:
                which = ("there is one forecast target" if starts.size == 1 else
                         "the forecast targets are constant")
                raise ValueError(f"obs[{n}]: at horizon {h} {which}, so the NMSE (normalised by "
                                 "their variance) is undefined")
            out[n, j] = np.sum((y - yhat) ** 2) / spread
    return out
