"""Input validation for the public inference entry points.

Shape and rank checks always run (they are static, so they also run under ``jit``). Value checks
(NaN / +inf, rows not log-normalised, lengths out of range, impossible observations) run only when
the argument is concrete, i.e. not a ``jax.core.Tracer``; inside somebody else's ``jit`` they are
skipped, so the public functions never force a host sync.

Value rules:

- ``log_pi0`` and each row of ``log_trans`` must be log-normalised (``|logsumexp| <= ATOL``).
  ``-inf`` entries (structural zeros) are allowed; NaN and ``+inf`` are not.
- ``log_lik`` may hold ``-inf`` (a state that cannot have produced the observation) but never
  NaN or ``+inf``, and every observed step must leave at least one state possible.
- Entries at padded steps (``t >= length``) and at missing observations (``mask[t] == False``)
  are ignored and may hold anything, NaN included.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

ATOL = 1e-6  # tolerance on |logsumexp(row)| for log-normalised rows


def is_concrete(*xs) -> bool:
    """True when none of ``xs`` is a tracer (value checks are then possible)."""
    return not any(isinstance(x, jax.core.Tracer) for x in xs)


def as_float(name: str, x):
    """``x`` as a floating JAX array (integers are cast to the default float)."""
    try:
        x = jnp.asarray(x)
    except TypeError as e:
        raise ValueError(f"{name}: expected an array, got {type(x).__name__}") from e
    if not jnp.issubdtype(x.dtype, jnp.floating):
        x = x.astype(jnp.result_type(float))
    return x


def _shape_error(name: str, expected: str, got) -> ValueError:
    return ValueError(f"{name}: expected shape {expected}; got {tuple(got)}")


def _np_logsumexp(x: np.ndarray, axis: int) -> np.ndarray:
    m = np.max(x, axis=axis, keepdims=True)
    m = np.where(np.isfinite(m), m, 0.0)
    with np.errstate(divide="ignore"):
        return np.log(np.sum(np.exp(x - m), axis=axis)) + np.squeeze(m, axis)


def _check_no_nan_posinf(name: str, x: np.ndarray) -> None:
    if np.isnan(x).any():
        idx = tuple(int(i) for i in np.argwhere(np.isnan(x))[0])
        raise ValueError(f"{name}: contains NaN (first at index {idx})")
    if np.isposinf(x).any():
        idx = tuple(int(i) for i in np.argwhere(np.isposinf(x))[0])
        raise ValueError(f"{name}: contains +inf (first at index {idx})")


def _check_log_normalised(name: str, x: np.ndarray, what: str) -> None:
    """``x (..., K)``; each last-axis vector must logsumexp to 0."""
    lse = _np_logsumexp(x, axis=-1)
    bad = ~(np.abs(lse) <= ATOL)
    if bad.any():
        idx = tuple(int(i) for i in np.argwhere(bad)[0])
        raise ValueError(
            f"{name}: {what} must be log-normalised (logsumexp = 0 within {ATOL:g}); "
            f"at index {idx} logsumexp = {float(lse[idx]):.6g}"
        )


# --------------------------------------------------------------------------- single sequence


def check_sequence(log_pi0, log_trans, log_lik, mask=None, length=None):
    """Validate one sequence; returns the arguments as JAX arrays (``mask`` as bool or None).

    Shapes: ``log_pi0 (K,)``, ``log_trans (K, K)`` or ``(T-1, K, K)``, ``log_lik (T, K)``,
    ``mask (T,)`` bool, ``length`` scalar int in ``[1, T]``.
    """
    log_lik = as_float("log_lik", log_lik)
    if log_lik.ndim != 2 or log_lik.shape[0] < 1 or log_lik.shape[1] < 1:
        raise _shape_error("log_lik", "(T, K) with T >= 1, K >= 1", log_lik.shape)
    T, K = log_lik.shape
    log_pi0 = as_float("log_pi0", log_pi0)
    if log_pi0.shape != (K,):
        raise _shape_error("log_pi0", f"(K,) with K={K} (from log_lik)", log_pi0.shape)
    log_trans = as_float("log_trans", log_trans)
    if log_trans.shape not in ((K, K), (T - 1, K, K)):
        raise _shape_error("log_trans", f"(K, K) or (T-1, K, K) with K={K}, T={T}", log_trans.shape)
    mask = _check_mask_shape(mask, (T,), "(T,)", f"T={T}")
    if length is not None:
        length = jnp.asarray(length)
        if length.shape != () or not jnp.issubdtype(length.dtype, jnp.integer):
            raise ValueError(
                f"length: expected a scalar integer; got shape {length.shape}, dtype {length.dtype}"
            )
    if is_concrete(log_pi0, log_trans, log_lik, mask, length):
        _check_values(
            np.asarray(log_pi0)[None],
            np.asarray(log_trans)[None],
            np.asarray(log_lik)[None],
            None if mask is None else np.asarray(mask)[None],
            None if length is None else np.asarray(length)[None],
            batched=False,
        )
    return log_pi0, log_trans, log_lik, mask, length


# --------------------------------------------------------------------------- batch


def check_batch(log_pi0, log_trans, log_lik, lengths=None, mask=None):
    """Validate a padded batch; returns the arguments as JAX arrays.

    Shapes: ``log_pi0 (K,)`` or ``(N, K)``, ``log_trans (K, K)`` or ``(N, T-1, K, K)``,
    ``log_lik (N, T, K)``, ``lengths (N,)`` int in ``[1, T]``, ``mask (N, T)`` bool.
    """
    log_lik = as_float("log_lik", log_lik)
    if log_lik.ndim != 3 or min(log_lik.shape) < 1:
        raise _shape_error("log_lik", "(N, T, K) with N, T, K >= 1", log_lik.shape)
    N, T, K = log_lik.shape
    log_pi0 = as_float("log_pi0", log_pi0)
    if log_pi0.shape not in ((K,), (N, K)):
        raise _shape_error("log_pi0", f"(K,) or (N, K) with N={N}, K={K}", log_pi0.shape)
    log_trans = as_float("log_trans", log_trans)
    if log_trans.shape not in ((K, K), (N, T - 1, K, K)):
        raise _shape_error(
            "log_trans", f"(K, K) or (N, T-1, K, K) with N={N}, K={K}, T={T}", log_trans.shape
        )
    mask = _check_mask_shape(mask, (N, T), "(N, T)", f"N={N}, T={T}")
    if lengths is not None:
        lengths = jnp.asarray(lengths)
        if lengths.shape != (N,) or not jnp.issubdtype(lengths.dtype, jnp.integer):
            raise ValueError(
                f"lengths: expected an integer array of shape (N,) with N={N}; "
                f"got shape {lengths.shape}, dtype {lengths.dtype}"
            )
    if is_concrete(log_pi0, log_trans, log_lik, mask, lengths):
        lp = np.asarray(log_pi0)
        lt = np.asarray(log_trans)
        _check_values(
            np.broadcast_to(lp, (N, K)),
            lt[None] if lt.ndim == 2 else lt,
            np.asarray(log_lik),
            None if mask is None else np.asarray(mask),
            None if lengths is None else np.asarray(lengths),
            batched=True,
        )
    return log_pi0, log_trans, log_lik, lengths, mask


# --------------------------------------------------------------------------- helpers


def _check_mask_shape(mask, shape, expected, sizes):
    if mask is None:
        return None
    mask = jnp.asarray(mask)
    if mask.shape != shape:
        raise _shape_error("mask", f"{expected} with {sizes}", mask.shape)
    if mask.dtype != jnp.bool_:
        if not jnp.issubdtype(mask.dtype, jnp.integer):
            raise ValueError(f"mask: expected a boolean array; got dtype {mask.dtype}")
        if is_concrete(mask) and not np.isin(np.asarray(mask), (0, 1)).all():
            raise ValueError("mask: integer masks must hold only 0 and 1")
        mask = mask.astype(bool)
    return mask


def _check_values(lp, lt, ll, mask, lengths, batched):
    """Host-side value checks. ``lp (N, K)``, ``lt (1 or N, [T-1,] K, K)``, ``ll (N, T, K)``,
    ``mask (N, T)`` or None, ``lengths (N,)`` or None."""
    N, T, K = ll.shape
    if lengths is not None:
        bad = (lengths < 1) | (lengths > T)
        if bad.any():
            n = int(np.argmax(bad))
            name = "lengths" if batched else "length"
            where = f"lengths[{n}] = " if batched else "length = "
            raise ValueError(f"{name}: must lie in [1, T] with T={T}; got {where}{lengths[n]}")
        lens = lengths
    else:
        lens = np.full((N,), T)
    t = np.arange(T)
    valid = t[None, :] < lens[:, None]  # (N, T)

    _check_no_nan_posinf("log_pi0", lp)
    _check_log_normalised("log_pi0", lp if batched else lp[0], "the initial distribution")

    if lt.ndim == 3:  # stationary (1, K, K)
        _check_no_nan_posinf("log_trans", lt[0])
        _check_log_normalised("log_trans", lt[0], "each row (from-state)")
    else:  # (N, T-1, K, K); transition t -> t+1 is used iff t + 1 < length
        sel = valid[:, 1:]
        rows = np.where(sel[..., None, None], lt, 0.0 if K == 1 else -np.log(K))
        rows = rows if batched else rows[0]
        _check_no_nan_posinf("log_trans", rows)
        _check_log_normalised("log_trans", rows, "each row (from-state)")

    observed = valid if mask is None else valid & mask
    llv = np.where(observed[..., None], ll, 0.0)
    _check_no_nan_posinf("log_lik", llv if batched else llv[0])
    impossible = np.all(np.isneginf(llv), axis=-1)
    if impossible.any():
        n, s = (int(i) for i in np.argwhere(impossible)[0])
        at = f"sequence {n}, step {s}" if batched else f"step {s}"
        raise ValueError(
            f"log_lik: every state has log-likelihood -inf at {at} (the observation is "
            "impossible under the model)"
        )
