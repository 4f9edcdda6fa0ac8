"""Sequences at the public boundary: validation, padding and lengths.

Users pass one sequence ``(T, D)``, a batch ``(N, T, D)`` or a list of ``(T_n, D)`` arrays;
inside the library every batch is padded to ``(N, T_max, D)`` with ``lengths (N,)``.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np


def is_int(value, low: int) -> bool:
    """An integer (not a bool) >= ``low``: the check behind every count argument."""
    return isinstance(value, (int, np.integer)) and not isinstance(value, bool) and value >= low


def is_real(value) -> bool:
    """A finite real number (not a bool): the check behind every scale, rate, tolerance and
    prior setting."""
    return (isinstance(value, (int, float, np.integer, np.floating))
            and not isinstance(value, bool) and bool(np.isfinite(value)))


class Standardization(NamedTuple):
    """Per-column statistics of the transition inputs ``[x, u]`` over the training data:
    ``loc (D+U,)``, ``scale (D+U,)`` and the range ``low, high (D+U,)``.

    Data, not spec: they travel with the :class:`~hybrid_ppl.model.Design` and the fit, so one
    compiled program serves every dataset of a shape."""

    loc: jax.Array
    scale: jax.Array
    low: jax.Array
    high: jax.Array

    def __call__(self, v):
        """``(v - loc) / scale`` for ``v (..., D+U)``."""
        return (v - self.loc) / self.scale

    def bound(self, x, margin, box=None):
        """``x (..., D)`` in the training range of the first D columns, then in ``box``
        (:func:`bounded`)."""
        D = x.shape[-1]
        return bounded(x, self.low[:D], self.high[:D], margin, box)

    @classmethod
    def identity(cls, dim: int) -> Standardization:
        return cls(jnp.zeros(dim), jnp.ones(dim), jnp.full(dim, -jnp.inf), jnp.full(dim, jnp.inf))


class Box(NamedTuple):
    """A box known about a system, in its observation space: ``low, high (D,)`` and which
    columns are ``periodic (D,)`` (bool, or None for none; angles that wrap, e.g. at
    ``[-pi, pi)``). A periodic column is wrapped into ``[low, high)``, the others are
    clipped to ``[low, high]`` (:func:`hybrid_ppl.envs.limits`,
    :func:`hybrid_ppl.forecast.check_bounds`)."""

    low: jax.Array
    high: jax.Array
    periodic: jax.Array | None

    @property
    def angles(self) -> tuple[int, ...]:
        """The periodic columns' indices: what ``RARHMM(angles=...)`` declares (e.g.
        ``hp.envs.limits("cartpole", "joint").angles == (1,)``)."""
        if self.periodic is None:
            return ()
        return tuple(int(i) for i in np.flatnonzero(np.asarray(self.periodic)))

    def apply(self, x):
        """``x (..., D)`` clipped into the box, periodic columns wrapped."""
        if self.periodic is None:
            return jnp.clip(x, self.low, self.high)
        wrapped = self.low + jnp.mod(x - self.low, jnp.where(self.periodic, self.high - self.low,
                                                             1.0))
        return jnp.where(self.periodic, wrapped, jnp.clip(x, self.low, self.high))

    def increment(self, x, x_next):
        """``x_next - x (..., D)``, periodic columns' the short way round, in ``[-P/2, P/2)``
        (``P = high - low``): the step a model of the dynamics sees, without the jump of a
        wrapped angle by ``P`` (the baselines' targets when fitted with a periodic box)."""
        d = x_next - x
        if self.periodic is None:
            return d
        period = jnp.where(self.periodic, self.high - self.low, 1.0)
        return jnp.where(self.periodic, jnp.mod(d + period / 2, period) - period / 2, d)

    def mean(self, x, axis: int = 0):
        """The mean of ``x`` over ``axis``, circular in the periodic columns (the angle of the
        mean unit vector): how an ensemble averages forecasts of an angle that wraps."""
        x = jnp.asarray(x)
        if self.periodic is None:
            return x.mean(axis)
        period = jnp.where(self.periodic, self.high - self.low, 2 * jnp.pi)
        angle = 2 * jnp.pi * (x - self.low) / period
        circ = self.low + period * jnp.mod(
            jnp.arctan2(jnp.sin(angle).mean(axis), jnp.cos(angle).mean(axis)), 2 * jnp.pi
        ) / (2 * jnp.pi)
        return jnp.where(self.periodic, circ, x.mean(axis))


def bounded(x, low, high, margin, box: Box | None = None):
    """``x`` clipped to ``[low, high]`` widened by ``margin`` times its width on each side
    (``margin`` None: not), then into ``box`` (None, or a :class:`Box` known about the system,
    :func:`hybrid_ppl.forecast.check_bounds`): how every forecast in the library stays near its
    data and inside the system's limits."""
    if margin is not None:
        pad = margin * (high - low)
        x = jnp.clip(x, low - pad, high + pad)
    return x if box is None else box.apply(x)


def standardization(batch: Batch) -> Standardization:
    """Mean, standard deviation (1 where a column is constant), minimum and maximum of
    ``[x_t, u_t]`` over the valid steps. Jittable."""
    v = jnp.concatenate([batch.obs, batch.act], -1)
    w = batch.valid[..., None].astype(v.dtype)
    n = jnp.sum(w)
    loc = jnp.sum(v * w, (0, 1)) / n
    sd = jnp.sqrt(jnp.sum((v - loc) ** 2 * w, (0, 1)) / n)
    valid = batch.valid[..., None]
    return Standardization(loc, jnp.where(sd > 1e-12, sd, 1.0),
                           jnp.min(jnp.where(valid, v, jnp.inf), (0, 1)),
                           jnp.max(jnp.where(valid, v, -jnp.inf), (0, 1)))


class Batch(NamedTuple):
    """Padded sequences: ``obs (N, T, D)``, ``act (N, T, U)`` (U may be 0), ``lengths (N,)``.

    ``act[:, t]`` is the action applied at step t; it drives the step ``t -> t+1``.
    """

    obs: jax.Array
    act: jax.Array
    lengths: jax.Array

    @property
    def valid(self) -> jax.Array:
        """(N, T) True at steps that hold data (not padding)."""
        return jnp.arange(self.obs.shape[1])[None, :] < self.lengths[:, None]


def _real(x, name: str) -> np.ndarray:
    """``x`` as float64; only real numbers (integer or float dtypes) are data."""
    arr = np.asarray(x)
    if arr.dtype.kind not in "iuf":
        raise ValueError(f"{name}: expected real numbers, got an array of dtype {arr.dtype}")
    return arr.astype(np.float64)


def _as_list(x, name: str, dim: int) -> list[np.ndarray]:
    if isinstance(x, (list, tuple)):
        seqs = [_real(s, f"{name}[{i}]") for i, s in enumerate(x)]
    else:
        arr = _real(x, name)
        if arr.ndim == 2:
            seqs = [arr]
        elif arr.ndim == 3:
            seqs = list(arr)
        else:
            raise ValueError(
                f"{name}: expected (T, {dim}), (N, T, {dim}) or a list of (T_n, {dim}) arrays; "
                f"got an array of shape {arr.shape}"
            )
    if not seqs:
        raise ValueError(f"{name}: got no sequences")
    for i, s in enumerate(seqs):
        if s.ndim != 2 or s.shape[1] != dim:
            raise ValueError(f"{name}[{i}]: expected shape (T, {dim}), got {s.shape}")
        if not np.all(np.isfinite(s)):
            raise ValueError(f"{name}[{i}]: contains NaN or Inf")
    return seqs


def as_batch(obs, act=None, *, obs_dim: int, act_dim: int, min_length: int = 1,
             lengths=None) -> Batch:
    """Validate user sequences and pad them into a :class:`Batch`.

    Args:
        obs: (T, D), (N, T, D), a list of (T_n, D), or a :class:`~hybrid_ppl.envs.Dataset`
            (then ``act`` comes from it; its all-zero actions are dropped for a model without
            inputs, like the bouncing ball's).
        act: same layout with U columns, or None when the model has no inputs (U = 0).
        min_length: shortest admissible sequence (e.g. lags + 1).
        lengths: optional (N,) true lengths of an already padded ``(N, T, D)`` batch.
    """
    from .config import require_x64

    require_x64()
    if hasattr(obs, "obs") and hasattr(obs, "act"):  # a Dataset
        if act is not None:
            raise ValueError("act: pass either a Dataset as obs or act, not both")
        obs, act = obs.obs, obs.act
        if act_dim == 0:
            if np.any(np.asarray(act) != 0):
                raise ValueError("obs: the Dataset has non-zero actions but the model has "
                                 "act_dim=0")
            act = None
    if act_dim == 0 and act is not None and all(
            np.ndim(a) >= 2 and np.shape(a)[-1] == 0
            for a in (act if isinstance(act, (list, tuple)) else [act])):
        act = None  # zero-width actions are no actions
    obs_l = _as_list(obs, "obs", obs_dim)
    if act is None:
        if act_dim > 0:
            raise ValueError(f"act: the model has act_dim={act_dim} inputs but act is None")
        act_l = [np.zeros((len(o), 0)) for o in obs_l]
    else:
        if act_dim == 0:
            raise ValueError("act: given to a model without inputs (act_dim=0)")
        act_l = _as_list(act, "act", act_dim)
        if len(act_l) != len(obs_l):
            raise ValueError(f"act: {len(act_l)} sequences but obs has {len(obs_l)}")
        for i, (o, a) in enumerate(zip(obs_l, act_l, strict=True)):
            if len(a) != len(o):
                raise ValueError(f"act[{i}]: length {len(a)} differs from obs[{i}] ({len(o)})")
    if lengths is None:
        lens = np.array([len(o) for o in obs_l])
    else:
        lens = np.asarray(lengths)
        if lens.shape != (len(obs_l),) or not np.issubdtype(lens.dtype, np.integer):
            raise ValueError(f"lengths: expected an integer array of shape ({len(obs_l)},), got "
                             f"{lens.dtype} of shape {lens.shape}")
        for i, (n, o) in enumerate(zip(lens, obs_l, strict=True)):
            if n > len(o):
                raise ValueError(f"lengths[{i}]: {int(n)} exceeds obs[{i}]'s {len(o)} steps")
    if np.any(lens < min_length):
        i = int(np.argmin(lens))
        raise ValueError(
            f"obs[{i}]: length {int(lens[i])} is shorter than the model needs ({min_length} "
            "= lags + 1)"
        )
    T = int(max(len(o) for o in obs_l))
    pad = lambda s: np.pad(s, ((0, T - len(s)), (0, 0)))  # noqa: E731
    return Batch(
        obs=jnp.asarray(np.stack([pad(o) for o in obs_l])),
        act=jnp.asarray(np.stack([pad(a) for a in act_l])),
        lengths=jnp.asarray(lens, dtype=jnp.int32),
    )
