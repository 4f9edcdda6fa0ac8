"""Log-space numerics shared by the sequential and the parallel passes.

A ``logsumexp`` here shifts by the max over the reduced axes (a constant for autodiff, 0 where the
max is not finite), so every term is exponentiated relative to the largest one and nothing that
matters at 1e-16 relative precision underflows; ``log 0`` is guarded so that impossible states
get ``-inf`` values with zero, not NaN, gradients.
"""

from __future__ import annotations

from functools import partial

import jax.numpy as jnp
from jax import lax


def _shift(x, axis):
    """``max`` over ``axis`` (an int or a tuple; keepdims, no gradient), 0 where it is not
    finite: a safe exp shift."""
    m = lax.stop_gradient(jnp.max(x, axis=axis, keepdims=True))
    return jnp.where(jnp.isfinite(m), m, 0.0)


def _flat(f, x):
    """``f(x)`` (elementwise) on a flat, materialised copy of ``x``. XLA's CPU backend vectorises
    ``exp`` / ``log`` only along a long minor axis, so on small ``(K, K, N)`` blocks the flat
    form is several times cheaper per element (benchmarks/README.md)."""
    y = lax.optimization_barrier(x.reshape(-1))
    return lax.optimization_barrier(f(y)).reshape(x.shape)


def _safe_log(s):
    """``log s`` for ``s >= 0``; ``-inf`` at 0 with a zero (not NaN) gradient there."""
    pos = s > 0
    return jnp.where(pos, jnp.log(jnp.where(pos, s, 1.0)), -jnp.inf)


def _lse(x, axis=-1, flat=False):
    """``logsumexp`` over one ``axis`` (dropped); ``-inf`` where every entry is, NaN-free grads.
    ``flat``: exp / log via :func:`_flat` (for the small per-step blocks inside the scans; on
    whole arrays the fused form is faster)."""
    m = _shift(x, axis)
    ex, lg = (partial(_flat, jnp.exp), partial(_flat, _safe_log)) if flat else (jnp.exp, _safe_log)
    return lg(jnp.sum(ex(x - m), axis=axis)) + jnp.squeeze(m, axis)  # the sum is >= 1 or 0


def _log_matmul(a, b):
    """Log-semiring product ``logsumexp_j (a[..., i, j] + b[..., j, k])``: ``a (..., I, J)``,
    ``b (..., J, K)`` -> ``(..., I, K)``."""
    return _lse(a[..., :, :, None] + b[..., None, :, :], axis=-2)


def _normalise(x, axes):
    """``x / sum(x)`` over ``axes``; 0 stays 0 where the sum is 0."""
    s = jnp.sum(x, axis=axes, keepdims=True)
    return x / jnp.where(s > 0, s, 1.0)


def _finite_or_zero(x):
    return jnp.where(jnp.isfinite(x), x, 0.0)
