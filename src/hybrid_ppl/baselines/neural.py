"""Neural-network baselines: an MLP one-step map (:class:`FNN`) and recurrent nets (:class:`RNN`,
:class:`LSTM`) that read ``[x_t, u_t]`` and predict ``x_{t+1}``.

    fits = LSTM(64).fit_many([(obs, act), ...], seed=0)   # obs (N,T,D), act (N,T,U), U may be 0
    fits[0].forecast(obs, act, 25)  # (N, T, 25, D);  fits[0].nmse(obs, act, [1, 10, 25])

Training (every family; ``spec.fit_many(datasets, seed)``):

* Held back: the last ``heldback`` (2) sequences of each dataset; the others train. Inputs
  ``[x_t, u_t]`` and targets are standardised by their training mean and standard deviation
  (scale 1 for a constant column, e.g. the ball's zero actions), stored in the fit.
* Adam with a cosine-decayed learning rate (``learning_rate`` to ``final_lr_fraction`` of it over
  ``num_steps``) and global-norm gradient clipping, on the mean squared standardised one-step
  error. FNN: mini-batches of ``batch_size`` (256) transitions. RNN / LSTM: teacher forced on
  ``batch_size`` windows of ``window`` consecutive steps (RNN 32 x 12, LSTM 16 x 25) at random
  positions, zero hidden state at each window start.
* Early stopping: every ``eval_every`` (25) steps the one-step loss on the held-back sequences
  (RNN / LSTM: whole sequences from a zero state) is computed; the parameters with the best
  held-back loss so far are kept and returned; training stops after ``patience`` (20)
  evaluations without improvement, or after ``num_steps``.
* Targets: ``"delta"`` (default) predicts the change ``x_{t+1} - x_t``, ``"next"`` ``x_{t+1}``
  itself. Measured on the 24-split protocol (benchmarks/bench_baselines.py) delta was better
  for every family on pendulum joint and trig and on cart-pole joint (h = 1 to 25), even though
  the jump of ``wrap(theta)`` by 2 pi makes rare outlier targets in the joint spaces. Fitted
  with the system's box (``fit_many(..., bounds=hp.envs.limits(...))``), a periodic column's
  change is taken the short way round (no jump), and the fits forecast inside that box.
* The budget fits the study on a 2-core CPU (all 24 splits of one task, every size, including
  compilation: FNN grid ~1.5 min, RNN ~3.5 min, LSTM ~4.5 min): ``num_steps=None`` takes the
  family's steps for the width (``_STEPS``), fewer for the large widths, whose steps cost most.
  Short windows (12 or 25 steps, more steps of training) gave better forecasts than 50 x 16 at
  the same cost on the trig spaces (the observations are the full state); on pendulum joint
  the LSTM gains from longer windows (h = 25: 0.65 / 0.58 / 0.54 with 12 / 25 / 50 steps, the
  last at 3x the time).
* Every dataset is fitted exactly as alone with the same ``seed`` (same host-drawn initial
  parameters, flax's default initialisers, and mini-batch draws). ``fit_many`` is one compiled
  program per (spec, shapes): the whole training loop is vmapped over groups of ``split_batch``
  datasets (0: all at once, the FNN default) and the groups run in sequence (``lax.map``). The
  recurrent nets default to ``split_batch=1``: XLA:CPU's batched matmuls made vmapped recurrent
  training 1.3-1.9x slower than the datasets in sequence at widths >= 32.

Forecasts follow :mod:`hybrid_ppl.baselines`: ``[n, t, h-1]`` predicts ``x_{t+h}`` from start
t, fed the true ``u_t .. u_{t+h-1}``; NaN past the end. FNN iterates its one-step map from the
true ``x_t``. RNN / LSTM run once over the observed sequence (the hidden state after ``(x_0,
u_0) .. (x_t, u_t)`` predicts ``x_{t+1}``), then from every start's (hidden state, prediction)
feed back their own predictions with the true actions, all starts at once. Every forecast state
(the fed-back ones too) is clipped to the range of the training observations widened by
``clip_margin`` (1.0) times its width on each side: on the bouncing ball the iterated relu FNN
otherwise diverged on 23 of 24 splits (h = 100 NMSE ~1e28); a forecast that stays in range is
unchanged.

Training and forecasts run in ``dtype`` (float32 by default: 2.3-2.7x faster than float64 on
this CPU, and far more precise than the errors measured); data in and forecasts out are float64.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from functools import partial
from typing import Any, ClassVar, NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax

from .. import forecast as _forecast
from ..config import require_x64
from ..data import Box, bounded, is_int

_ACTIVATIONS = {"relu": nn.relu, "tanh": nn.tanh, "gelu": nn.gelu, "elu": nn.elu}
_CELLS = {"simple": nn.SimpleCell, "lstm": nn.OptimizedLSTMCell}


# ---- networks ------------------------------------------------------------------------------
class _MLP(nn.Module):
    """``layers`` hidden Dense layers of ``width``, then a linear output of ``out``."""

    width: int
    layers: int
    out: int
    activation: str
    dtype: Any

    @nn.compact
    def __call__(self, v):
        act = _ACTIVATIONS[self.activation]
        for i in range(self.layers):
            v = act(nn.Dense(self.width, dtype=self.dtype, param_dtype=self.dtype,
                             name=f"hidden_{i}")(v))
        return nn.Dense(self.out, dtype=self.dtype, param_dtype=self.dtype, name="out")(v)


class _Stacked(nn.Module):
    """One time step of ``layers`` stacked cells and a linear readout of the top hidden state:
    ``(carry, v (..., D+U)) -> (carry, y (..., out))``; ``carry`` is a tuple over layers."""

    cell: str
    width: int
    layers: int
    out: int
    dtype: Any

    @nn.compact
    def __call__(self, carry, v):
        new, h = [], v
        for i in range(self.layers):
            c, h = _CELLS[self.cell](self.width, dtype=self.dtype, param_dtype=self.dtype,
                                     name=f"cell_{i}")(carry[i], h)
            new.append(c)
        return tuple(new), nn.Dense(self.out, dtype=self.dtype, param_dtype=self.dtype,
                                    name="readout")(h)


def _zero_carry(cell: str, width: int, layers: int, batch: tuple[int, ...], dtype):
    """The zero hidden state, a tuple over layers (LSTM: ``(c, h)`` each ``(*batch, width)``)."""
    z = jnp.zeros((*batch, width), dtype)
    return tuple((z, z) if cell == "lstm" else z for _ in range(layers))


# ---- standardisation -----------------------------------------------------------------------
class _Stats(NamedTuple):
    """Column statistics: ``loc (C,)``, ``scale (C,)``."""

    loc: jax.Array
    scale: jax.Array


def _stats(v) -> _Stats:
    """Mean and standard deviation over all leading axes of ``v (..., C)`` (scale 1 where a
    column is constant)."""
    v = v.reshape(-1, v.shape[-1])
    loc, sd = v.mean(0), v.std(0)
    return _Stats(loc, jnp.where(sd > 1e-6 * (1 + jnp.abs(loc)), sd, 1.0))


class _Norm(NamedTuple):
    """Input statistics of ``[x, u]``, target statistics, and the range of the training
    observations ``lo, hi (D,)``."""

    inp: _Stats
    out: _Stats
    lo: jax.Array
    hi: jax.Array


def _inputs(norm: _Norm, x, u):
    """Standardised net input ``[x, u] (..., D+U)``."""
    return (jnp.concatenate([x, u], -1) - norm.inp.loc) / norm.inp.scale


def _targets(target: str, obs, box=None):
    """Training targets for steps ``t = 0 .. T-2`` of ``obs (..., T, D)``; with a periodic
    ``box`` (:class:`~hybrid_ppl.data.Box`) the increment of a periodic column is taken the
    short way round (``"next"``: ``x_t`` plus it, the next observation unwrapped)."""
    x, nxt = obs[..., :-1, :], obs[..., 1:, :]
    if box is None:
        return nxt - x if target == "delta" else nxt
    d = box.increment(x, nxt)
    return d if target == "delta" else x + d


def _next(target: str, norm: _Norm, x, y):
    """Next observation from the standardised net output ``y`` at current ``x``."""
    y = y * norm.out.scale + norm.out.loc
    return x + y if target == "delta" else y


def _clip(spec, norm: _Norm, x, bounds=None):
    """``x`` kept near the training range (:func:`hybrid_ppl.data.bounded`) and inside
    ``bounds`` (None or a :class:`~hybrid_ppl.data.Box`)."""
    return bounded(x, norm.lo, norm.hi, spec.clip_margin, bounds)


# ---- specs ---------------------------------------------------------------------------------
@dataclass(frozen=True)
class _Spec:
    """Sizes and training budget shared by every family (see the module docstring).
    ``num_steps=None``: the family's default for this width (:meth:`resolved`).
    ``split_batch``: datasets vmapped together in :meth:`fit_many` (0: all)."""

    # (largest width, num_steps): the default number of optimiser steps by width
    _STEPS: ClassVar[tuple[tuple[int, int], ...]] = ((10**9, 1000),)

    width: int
    layers: int = 2
    target: str = "delta"
    num_steps: int | None = None
    batch_size: int = 256
    split_batch: int = 0
    learning_rate: float = 3e-3
    final_lr_fraction: float = 0.05
    clip_norm: float = 1.0
    eval_every: int = 25
    patience: int = 20
    heldback: int = 2
    clip_margin: float | None = 1.0
    dtype: str = "float32"

    def __post_init__(self):
        for name in ("width", "layers", "batch_size", "eval_every", "patience", "heldback"):
            if not is_int(getattr(self, name), 1):
                raise ValueError(f"{name}: expected a positive int, got {getattr(self, name)!r}")
        if self.num_steps is not None and not is_int(self.num_steps, 1):
            raise ValueError(f"num_steps: expected a positive int or None, got {self.num_steps!r}")
        if not is_int(self.split_batch, 0):
            raise ValueError(f"split_batch: expected a non-negative int, got {self.split_batch!r}")
        for name in ("learning_rate", "clip_norm"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (
                    math.isfinite(v) and v > 0):
                raise ValueError(f"{name}: expected a positive finite number, got {v!r}")
        m = self.clip_margin
        if m is not None and (isinstance(m, bool) or not isinstance(m, (int, float))
                              or not (math.isfinite(m) and m >= 0)):
            raise ValueError(f"clip_margin: expected a non-negative number or None, got {m!r}")
        f = self.final_lr_fraction
        if isinstance(f, bool) or not isinstance(f, (int, float)) or not 0 <= f <= 1:
            raise ValueError(f"final_lr_fraction: expected a number in [0, 1], got {f!r}")
        if self.target not in ("next", "delta"):
            raise ValueError(f"target: expected 'next' or 'delta', got {self.target!r}")
        if self.dtype not in ("float32", "float64"):
            raise ValueError(f"dtype: expected 'float32' or 'float64', got {self.dtype!r}")

    def resolved(self):
        """This spec with ``num_steps=None`` replaced by the family's default for ``width`` (the
        first row of ``_STEPS`` whose largest width is >= ``width``, else the last row)."""
        if self.num_steps is not None:
            return self
        row = next((r for r in self._STEPS if self.width <= r[0]), self._STEPS[-1])
        return replace(self, num_steps=row[1])

    @property
    def _dtype(self):
        return jnp.dtype(self.dtype)

    def _optimizer(self):
        lr = optax.cosine_decay_schedule(self.learning_rate, self.num_steps,
                                         alpha=self.final_lr_fraction)
        return optax.chain(optax.clip_by_global_norm(self.clip_norm), optax.adam(lr))

    def fit_many(self, datasets, seed: int = 0, bounds=None) -> list[NeuralFit]:
        """Fit every dataset of ``datasets`` (a list of ``(obs (N,T,D), act (N,T,U))`` pairs of
        the same shapes, or Datasets) in one compiled program; returns one fit per dataset.
        ``bounds``: None or the box known about the system, ``(low (D,), high (D,)[, periodic
        (D,)])`` (:func:`hybrid_ppl.envs.limits`): a periodic column's targets are its wrapped
        increments (:meth:`~hybrid_ppl.data.Box.increment`, no jump of a period where the
        angle wraps), and the fits forecast inside the box unless told another."""
        require_x64()
        if not is_int(seed, 0):
            raise ValueError(f"seed: expected a non-negative int, got {seed!r}")
        obs, act = _check_datasets(datasets)
        box = _forecast.check_bounds(bounds, obs.shape[-1])
        N, T, _ = obs.shape[1:]
        spec = self.resolved()
        if N <= self.heldback:
            raise ValueError(f"datasets: each dataset needs more than heldback={self.heldback} "
                             f"sequences (training ones besides the held-back), got {N}")
        if T < 2:
            raise ValueError(f"datasets: sequences need at least 2 steps, got T={T}")
        dt, rng = self._dtype, np.random.default_rng(seed)
        params = _init_params(spec, obs.shape[-1], act.shape[-1], rng)
        draws = _schedule(spec, N - self.heldback, T, rng)
        train_box = None if box is None or box.periodic is None else _cast(box, dt)
        params, norm, hist = _fit_splits(spec, jnp.asarray(obs, dt), jnp.asarray(act, dt),
                                         params, draws, train_box)
        params, norm, hist = jax.device_get((params, norm, hist))
        return [NeuralFit(spec, jax.tree.map(lambda a, i=i: a[i], params),
                          jax.tree.map(lambda a, i=i: a[i], norm), hist[i], obs.shape[-1],
                          act.shape[-1], box) for i in range(obs.shape[0])]


@dataclass(frozen=True)
class FNN(_Spec):
    """MLP one-step map ``[x_t, u_t] -> x_{t+1}``: ``layers`` hidden layers of ``width`` with
    ``activation`` (relu: better than tanh / gelu at h = 10 and 25 on pendulum trig)."""

    _STEPS: ClassVar = ((32, 3000), (64, 2000), (128, 1000), (256, 400), (512, 150))

    activation: str = "relu"

    def __post_init__(self):
        super().__post_init__()
        if self.activation not in _ACTIVATIONS:
            raise ValueError(f"activation: expected one of {sorted(_ACTIVATIONS)}, "
                             f"got {self.activation!r}")

    def _module(self, out: int):
        return _MLP(self.width, self.layers, out, self.activation, self._dtype)


@dataclass(frozen=True)
class _Recurrent(_Spec):
    """Stacked recurrent cells reading ``[x_t, u_t]``; the top hidden state predicts
    ``x_{t+1}`` through a linear readout. Trained on windows of ``window`` steps
    (``min(window, T-1)``)."""

    batch_size: int = 32
    split_batch: int = 1
    window: int = 12

    def __post_init__(self):
        super().__post_init__()
        if not is_int(self.window, 1):
            raise ValueError(f"window: expected a positive int, got {self.window!r}")

    _cell: ClassVar[str] = "simple"

    def _module(self, out: int):
        return _Stacked(self._cell, self.width, self.layers, out, self._dtype)

    def _carry(self, batch: tuple[int, ...]):
        return _zero_carry(self._cell, self.width, self.layers, batch, self._dtype)


@dataclass(frozen=True)
class RNN(_Recurrent):
    """Elman RNN (``flax.linen.SimpleCell``, tanh) with ``layers`` stacked cells of ``width``."""

    _STEPS: ClassVar = ((32, 3000), (64, 2000), (128, 1000), (256, 150))
    _cell: ClassVar[str] = "simple"


@dataclass(frozen=True)
class LSTM(_Recurrent):
    """LSTM (``flax.linen.OptimizedLSTMCell``) with ``layers`` stacked cells of ``width``.
    Windows of 25 x 16: as good as 12 x 32 on the trig spaces and better on pendulum joint."""

    _STEPS: ClassVar = ((16, 3000), (32, 2000), (64, 800), (128, 250))
    _cell: ClassVar[str] = "lstm"

    batch_size: int = 16
    window: int = 25


# ---- training ------------------------------------------------------------------------------
def _norm(spec: _Spec, obs, act, box=None) -> _Norm:
    """Statistics of the inputs at steps 0..T-2 and of the targets, from ``obs (N,T,D)``."""
    v = jnp.concatenate([obs[:, :-1], act[:, :-1]], -1)
    x = obs.reshape(-1, obs.shape[-1])
    return _Norm(_stats(v), _stats(_targets(spec.target, obs, box)), x.min(0), x.max(0))


def _fnn_loss(net, norm: _Norm, params, x, u, y):
    """Mean squared standardised error of transitions ``x, u (B, .) -> y (B, D)`` (raw)."""
    pred = net.apply(params, _inputs(norm, x, u))
    return jnp.mean(((y - norm.out.loc) / norm.out.scale - pred) ** 2)


def _seq_loss(spec: _Recurrent, net, norm: _Norm, params, obs, act, box=None):
    """Teacher-forced loss over sequences ``obs (B, L+1, D)``, ``act (B, L+1, U)`` from zero
    state: the hidden state after step t predicts ``x_{t+1}``, t = 0..L-1."""
    v = jnp.moveaxis(_inputs(norm, obs[:, :-1], act[:, :-1]), 1, 0)  # (L, B, D+U)
    _, pred = jax.lax.scan(lambda c, vt: net.apply(params, c, vt), spec._carry(obs.shape[:1]), v)
    y = (_targets(spec.target, obs, box) - norm.out.loc) / norm.out.scale  # (B, L, D)
    return jnp.mean((jnp.moveaxis(pred, 0, 1) - y) ** 2)


def _init_params(spec: _Spec, obs_dim: int, act_dim: int, rng: np.random.Generator):
    """Initial parameters drawn on the host with flax's default initialisers (LeCun-normal
    kernels, orthogonal recurrent kernels, zero biases): no compiled random-number code."""
    dt = spec._dtype
    v = jax.ShapeDtypeStruct((1, obs_dim + act_dim), dt)
    args = (v,) if isinstance(spec, FNN) else (spec._carry((1,)), v)
    shapes = jax.eval_shape(spec._module(obs_dim).init, jax.random.key(0), *args)

    def draw(path, leaf):
        names = [getattr(k, "key", "") for k in path]
        if names[-1] == "bias":
            return np.zeros(leaf.shape, dt)
        if names[-2] in ("h", "hi", "hf", "hg", "ho") and names[-3].startswith("cell_"):
            q, r = np.linalg.qr(rng.standard_normal(leaf.shape))
            return (q * np.sign(np.diag(r))).astype(dt)
        z = rng.standard_normal(leaf.shape)  # truncated at 2 sd (redrawn), as flax
        while np.any(bad := np.abs(z) > 2):
            z[bad] = rng.standard_normal(int(bad.sum()))
        return (z / 0.87962566103423978 / np.sqrt(leaf.shape[0])).astype(dt)

    return jax.tree_util.tree_map_with_path(draw, shapes)


def _schedule(spec: _Spec, num_train: int, T: int, rng: np.random.Generator):
    """Mini-batch draws for every optimiser step, ``(R, eval_every, B)`` integer arrays: FNN the
    transition index into the ``num_train * (T-1)`` training transitions; RNN / LSTM ``(sequence,
    window start)``."""
    R, E = _rounds(spec), spec.eval_every
    if isinstance(spec, FNN):
        n = num_train * (T - 1)
        return (rng.integers(0, n, (R, E, min(spec.batch_size, n)), dtype=np.int32),)
    L = min(spec.window, T - 1)
    return (rng.integers(0, num_train, (R, E, spec.batch_size), dtype=np.int32),
            rng.integers(0, T - L, (R, E, spec.batch_size), dtype=np.int32))


def _rounds(spec: _Spec) -> int:
    """Number of evaluations: ``ceil(num_steps / eval_every)``."""
    return -(-spec.num_steps // spec.eval_every)


def _fit_one(spec: _Spec, obs, act, params, draws, box=None):
    """Train on one dataset ``obs (N,T,D)``, ``act (N,T,U)`` from ``params`` with the mini-batch
    ``draws`` of :func:`_schedule` (targets :func:`_targets` with ``box``); returns ``(best
    params, norm, held-back loss per evaluation (R,), NaN after the stop)``."""
    N, T, D = obs.shape
    U, n_tr = act.shape[-1], N - spec.heldback
    tr_obs, tr_act, ho_obs, ho_act = obs[:n_tr], act[:n_tr], obs[n_tr:], act[n_tr:]
    norm = _norm(spec, tr_obs, tr_act, box)
    net = spec._module(D)
    if isinstance(spec, FNN):
        x, u = tr_obs[:, :-1].reshape(-1, D), tr_act[:, :-1].reshape(n_tr * (T - 1), U)
        y = _targets(spec.target, tr_obs, box).reshape(-1, D)

        def loss(p, i):
            return _fnn_loss(net, norm, p, x[i[0]], u[i[0]], y[i[0]])

        h_n = spec.heldback * (T - 1)
        held = partial(_fnn_loss, net, norm, x=ho_obs[:, :-1].reshape(h_n, D),
                       u=ho_act[:, :-1].reshape(h_n, U),
                       y=_targets(spec.target, ho_obs, box).reshape(h_n, D))
    else:
        steps = jnp.arange(min(spec.window, T - 1) + 1)

        def loss(p, i):
            s, t = i[0][:, None], i[1][:, None] + steps
            return _seq_loss(spec, net, norm, p, tr_obs[s, t], tr_act[s, t], box)

        held = partial(_seq_loss, spec, net, norm, obs=ho_obs, act=ho_act, box=box)

    opt = spec._optimizer()

    def sgd(carry, i):
        p, st = carry
        upd, st = opt.update(jax.grad(loss)(p, i), st, p)
        return (optax.apply_updates(p, upd), st), None

    def body(s):
        p, st, best_p, best, wait, r, hist = s
        (p, st), _ = jax.lax.scan(sgd, (p, st), tuple(d[r] for d in draws))
        lo = held(p)
        better = lo < best
        best_p = jax.tree.map(lambda a, b: jnp.where(better, a, b), p, best_p)
        return (p, st, best_p, jnp.where(better, lo, best), jnp.where(better, 0, wait + 1), r + 1,
                hist.at[r].set(lo))

    def cond(s):
        return (s[5] < _rounds(spec)) & (s[4] < spec.patience)

    init = (params, opt.init(params), params, held(params), jnp.int32(0), jnp.int32(0),
            jnp.full(_rounds(spec), jnp.nan, obs.dtype))
    _, _, best_p, _, _, _, hist = jax.lax.while_loop(cond, body, init)
    return best_p, norm, hist


@partial(jax.jit, static_argnames="spec")
def _fit_splits(spec: _Spec, obs, act, params, draws, box=None):
    """``_fit_one`` on every dataset of ``obs (S,N,T,D)``, ``act (S,N,T,U)`` (the initial
    ``params``, the ``draws`` and the ``box`` are shared): vmapped over groups of
    ``split_batch`` datasets, the groups in sequence (``lax.map``), all in one program."""
    def one(oa):
        return _fit_one(spec, *oa, params, draws, box)

    if spec.split_batch == 0 or spec.split_batch >= obs.shape[0]:
        return jax.vmap(one)((obs, act))
    return jax.lax.map(one, (obs, act), batch_size=spec.split_batch if spec.split_batch > 1
                       else None)


# ---- forecasting ---------------------------------------------------------------------------
def _future_actions(act, first: int, horizon: int):
    """``(H', N, T, U)``: ``[k, n, t] = act[n, t + first + k]`` (clipped at the end)."""
    T = act.shape[1]
    idx = jnp.clip(jnp.arange(T)[None, :] + first + jnp.arange(horizon)[:, None], 0, T - 1)
    return jnp.moveaxis(act[:, idx], 1, 0)


def _mask_past_end(pred):
    """NaN where ``t + h > T - 1`` in ``pred (N, T, H, D)``."""
    T, H = pred.shape[1:3]
    ok = jnp.arange(T)[:, None] + 1 + jnp.arange(H)[None, :] <= T - 1
    return jnp.where(ok[None, :, :, None], pred, jnp.nan)


@partial(jax.jit, static_argnames=("spec", "horizon"))
def _forecast_fnn(spec: FNN, params, norm: _Norm, obs, act, horizon: int, bounds=None):
    """Iterate the one-step map from every true ``x_t``: ``(N, T, H, D)``."""
    net = spec._module(obs.shape[-1])

    def step(x, u):
        y = net.apply(params, _inputs(norm, x, u))
        x = _clip(spec, norm, _next(spec.target, norm, x, y), bounds)
        return x, x

    _, pred = jax.lax.scan(step, obs, _future_actions(act, 0, horizon))  # (H, N, T, D)
    return _mask_past_end(jnp.moveaxis(pred, 0, 2))


@partial(jax.jit, static_argnames=("spec", "horizon"))
def _forecast_recurrent(spec: _Recurrent, params, norm: _Norm, obs, act, horizon: int,
                        bounds=None):
    """Filter over the observed sequence, then roll out from every start: ``(N, T, H, D)``."""
    N, T, D = obs.shape
    net = spec._module(D)

    def filt(c, xu):
        c, y = net.apply(params, c, _inputs(norm, *xu))
        return c, (c, _clip(spec, norm, _next(spec.target, norm, xu[0], y), bounds))

    xs = (jnp.moveaxis(obs, 1, 0), jnp.moveaxis(act, 1, 0))
    _, (carry, first) = jax.lax.scan(filt, spec._carry((N,)), xs)  # (T, N, ...), (T, N, D)
    carry = jax.tree.map(lambda a: jnp.moveaxis(a, 0, 1), carry)  # (N, T, ...)
    first = jnp.moveaxis(first, 0, 1)

    def step(cx, u):
        c, x = cx
        c, y = net.apply(params, c, _inputs(norm, x, u))
        x = _clip(spec, norm, _next(spec.target, norm, x, y), bounds)
        return (c, x), x

    _, rest = jax.lax.scan(step, (carry, first), _future_actions(act, 1, horizon - 1))
    pred = jnp.concatenate([first[:, :, None], jnp.moveaxis(rest, 0, 2)], 2)
    return _mask_past_end(pred)


# ---- fits ----------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class NeuralFit:
    """A trained baseline: ``spec``, ``params`` (flax tree), ``norm`` (input / target
    statistics), ``history`` (held-back loss per evaluation, NaN after the stop), sizes, and
    ``bounds`` (the box it was fitted with, or None: its forecasts' default)."""

    spec: _Spec
    params: Any = field(repr=False)
    norm: _Norm = field(repr=False)
    history: np.ndarray = field(repr=False)
    obs_dim: int
    act_dim: int
    bounds: Box | None = field(default=None, repr=False)

    @property
    def num_params(self) -> int:
        """Number of trainable parameters."""
        return int(sum(np.size(a) for a in jax.tree.leaves(self.params)))

    def forecast(self, obs, act=None, horizon: int = 1, bounds=None) -> np.ndarray:
        """``(N, T, H, D)`` forecasts: ``[n, t, h-1]`` predicts ``x_{t+h}`` from start t with
        the true ``u_t .. u_{t+h-1}``; NaN where ``t + h > T - 1``. ``act`` may be None when
        the fit has no inputs. ``bounds``: None (the fit's own, :attr:`bounds`) or ``(low (D,),
        high (D,)[, periodic (D,)])``, a box every forecast state is kept in besides the
        training range (as :meth:`hybrid_ppl.FitResult.forecast`)."""
        require_x64()
        if not is_int(horizon, 1):
            raise ValueError(f"horizon: expected a positive int, got {horizon!r}")
        obs, act = _check_pair(obs, act, self.obs_dim, self.act_dim)
        bounds = self.bounds if bounds is None else _forecast.check_bounds(bounds, self.obs_dim)
        dt = self.spec._dtype
        if bounds is not None:
            bounds = _cast(bounds, dt)
        f = _forecast_fnn if isinstance(self.spec, FNN) else _forecast_recurrent
        pred = f(self.spec, self.params, self.norm, jnp.asarray(obs, dt), jnp.asarray(act, dt),
                 int(horizon), bounds)
        return np.asarray(pred, dtype=np.float64)

    def nmse(self, obs, act=None, horizons=(1,), bounds=None) -> dict:
        """Protocol NMSE averaged over sequences: ``{h: value}``."""
        horizons = list(np.atleast_1d(np.asarray(horizons, dtype=object)))
        if not horizons or not all(is_int(h, 1) for h in horizons):
            raise ValueError(f"horizons: expected positive integers, got {horizons!r}")
        horizons = [int(h) for h in horizons]
        obs, act = _check_pair(obs, act, self.obs_dim, self.act_dim)
        pred = self.forecast(obs, act, max(horizons), bounds)
        N, T = obs.shape[:2]
        per_seq = _forecast.nmse(obs, pred, np.full(N, T), horizons, first_start=0)
        return dict(zip(horizons, np.nanmean(per_seq, 0).tolist(), strict=True))


# ---- validation ----------------------------------------------------------------------------
def _cast(box: Box, dt) -> Box:
    return box._replace(low=box.low.astype(dt), high=box.high.astype(dt))


def _check_array(x, name: str, ndim: int = 3) -> np.ndarray:
    try:
        arr = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{name}: expected a numeric array, got {type(x).__name__}") from e
    if arr.ndim != ndim:
        raise ValueError(f"{name}: expected {ndim} dimensions (N, T, .), got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: contains NaN or infinite values")
    return arr


def _check_pair(obs, act, obs_dim=None, act_dim=None, name: str = ""):
    """Validated float64 ``obs (N,T,D)``, ``act (N,T,U)`` (``act`` None means U = 0)."""
    obs = _check_array(obs, f"{name}obs")
    N, T, D = obs.shape
    if act is None:
        if act_dim:
            raise ValueError(f"{name}act: the fit has {act_dim} inputs, act is required")
        act = np.zeros((N, T, 0))
    act = _check_array(act, f"{name}act")
    if act.shape[:2] != (N, T):
        raise ValueError(f"{name}act: expected shape ({N}, {T}, U) to match obs, got {act.shape}")
    if obs_dim is not None and D != obs_dim:
        raise ValueError(f"{name}obs: the fit has obs_dim {obs_dim}, got shape {obs.shape}")
    if act_dim is not None and act.shape[2] != act_dim:
        raise ValueError(f"{name}act: the fit has act_dim {act_dim}, got shape {act.shape}")
    return obs, act


def _check_datasets(datasets):
    """Stacked ``obs (S,N,T,D)``, ``act (S,N,T,U)`` from a list of pairs / Datasets."""
    if not isinstance(datasets, (list, tuple)) or not datasets:
        raise ValueError("datasets: expected a non-empty list of (obs, act) pairs or Datasets")
    pairs = []
    for i, d in enumerate(datasets):
        if hasattr(d, "obs"):
            d = (d.obs, getattr(d, "act", None))
        if not isinstance(d, (list, tuple)) or len(d) != 2:
            raise ValueError(f"datasets[{i}]: expected an (obs, act) pair or a Dataset")
        pairs.append(_check_pair(*d, name=f"datasets[{i}]."))
    shapes = {(o.shape, a.shape) for o, a in pairs}
    if len(shapes) != 1:
        raise ValueError(f"datasets: all datasets must have the same shapes, got {sorted(shapes)}")
    return np.stack([o for o, _ in pairs]), np.stack([a for _, a in pairs])
