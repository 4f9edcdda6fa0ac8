"""Padded ragged batches: valid-step masks, neutral padding, layouts and chunks of sequences.

A batch is ``log_lik (N, T, K)`` with optional ``lengths (N,)`` (steps ``t >= lengths[n]`` are
padding) and ``mask (N, T)`` (``False``: a missing observation). Both become data, not control
flow: the likelihood is 0 at missing and padded steps and a padded transition is all 0 (all-ones
in probability space), so padding neither adds nor removes probability mass, whatever it held (NaN
included). The same helpers serve one sequence (``(T, K)``, scalar ``length``).

Inside the sequential kernels arrays are time-major, state-major, batch-minor (``ll (T, K, N)``),
so the per-step ``(K, K, N)`` blocks are contiguous ``lax.scan`` slices and every reduction over
states is over a major axis. Large batches are run as a ``lax.map`` over chunks of sequences whose
``(n, T-1, K, K)`` working set is about :data:`CHUNK_BYTES`: small enough to stay in cache between
the passes and to come from XLA's reused temporaries instead of freshly mapped memory. The chunk
loop itself costs, so a batch is split only when it makes at least 2 chunks (measurements in
benchmarks/README.md).
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
from jax import lax

CHUNK_BYTES = 4 * 2**20  # target (n, T-1, K, K) float64 working set of one chunk


def _valid_steps(lengths, T):
    """``t < lengths``: ``(T,)`` for a scalar length, ``(N, T)`` for ``(N,)``; None for None."""
    return None if lengths is None else jnp.arange(T) < jnp.asarray(lengths)[..., None]


def _observed(log_lik, valid, mask):
    """``log_lik (..., T, K)`` with 0 (no likelihood) at padded and missing steps."""
    observed = valid if mask is None else (mask if valid is None else valid & mask)
    return log_lik if observed is None else jnp.where(observed[..., None], log_lik, 0.0)


def _prepare_batch(log_lik, mask, lengths):
    """``valid (N, T)`` or None, ``ll (N, T, K)`` with 0 at missing / padded steps."""
    valid = _valid_steps(lengths, log_lik.shape[-2])
    return valid, _observed(log_lik, valid, mask)


def _prepare(log_lik, mask, length):
    """One sequence: ``valid (T,)`` (all True without ``length``) and ``ll (T, K)``."""
    valid, ll = _prepare_batch(log_lik, mask, length)
    return (jnp.ones(log_lik.shape[:1], bool) if valid is None else valid), ll


def _prepare_sequence(log_trans, log_lik, mask, length):
    """One sequence: ``valid (T,)``, ``ll (T, K)`` and ``log_trans (T-1, K, K)`` (a stationary
    ``(K, K)`` broadcast) with neutral padding."""
    T, K = log_lik.shape
    if log_trans.ndim == 2:
        log_trans = jnp.broadcast_to(log_trans, (T - 1, K, K))
    valid, ll = _prepare(log_lik, mask, length)
    return valid, ll, (log_trans if length is None else _neutral_padding(log_trans, valid))


def _prepare_tm(log_lik, mask, lengths):
    """``valid (N, T)`` or None and time-major ``ll (T, K, N)`` (0 at missing / padded steps)."""
    valid, ll = _prepare_batch(log_lik, mask, lengths)
    return valid, jnp.transpose(ll, (1, 2, 0))


def _neutral_padding(log_trans, valid):
    """Time-varying ``log_trans (..., T-1, K, K)`` with the transitions into padded steps set to
    0 (all-ones; neutral for sum- and max-product); ``valid (..., T)`` or None."""
    return log_trans if valid is None else jnp.where(valid[..., 1:, None, None], log_trans, 0.0)


def _mask_steps(x, valid, fill):
    """``x (..., T, K)`` with ``fill`` at padded steps."""
    return x if valid is None else jnp.where(valid[..., None], x, fill)


def _batch_major(x):
    """``(T, K, N)`` -> ``(N, T, K)``."""
    return jnp.transpose(x, (2, 0, 1))


def _broadcast_pi0(log_pi0, log_lik):
    """Shared ``(K,)`` or per-sequence ``(N, K)`` -> ``(N, K)``."""
    return jnp.broadcast_to(log_pi0, log_lik.shape[:1] + log_pi0.shape[-1:])


def _one(batch_kernel, log_pi0, log_trans, log_lik, mask, length, **kw):
    """Run a batched kernel on one sequence (a batch of one) and drop the batch axis."""
    lt = log_trans if log_trans.ndim == 2 else log_trans[None]
    out = batch_kernel(
        log_pi0[None],
        lt,
        log_lik[None],
        None if length is None else jnp.reshape(length, (1,)),
        None if mask is None else mask[None],
        **kw,
    )
    return type(out)(*(x[0] for x in out))


def _vmap_sequences(kernel, log_pi0, log_trans, log_lik, lengths, mask, **kw):
    """A one-sequence ``kernel(log_pi0, log_trans, log_lik, mask, length)`` vmapped over a batch
    (``log_pi0`` and a stationary ``log_trans`` may be shared)."""
    axes = (
        0 if log_pi0.ndim == 2 else None,
        0 if log_trans.ndim == 4 else None,
        0,
        None if mask is None else 0,
        None if lengths is None else 0,
    )
    f = partial(kernel, **kw) if kw else kernel
    return jax.vmap(f, in_axes=axes)(log_pi0, log_trans, log_lik, mask, lengths)


def _chunk_size(N, T, K):
    """Static number of sequences per chunk, or None to run the batch in one piece."""
    per_seq = 8 * max(T - 1, 1) * K * K
    nc = max(1, CHUNK_BYTES // per_seq)
    if N < 2 * nc:
        return None
    # prefer a divisor of N near nc (no remainder piece, whose outputs must be concatenated)
    for d in range(nc, nc // 2, -1):
        if N % d == 0:
            return d
    return nc


def _map_chunks(core, nc, log_pi0, log_trans, log_lik, lengths, mask):
    """``core`` over chunks of ``nc`` sequences (``lax.map``), plus a remainder piece if any."""
    N = log_lik.shape[0]
    shared = log_trans.ndim == 2
    xs = (log_pi0, None if shared else log_trans, log_lik, lengths, mask)

    def run(lp, lt, ll, ln, mk):
        return core(lp, log_trans if shared else lt, ll, ln, mk)

    n0 = (N // nc) * nc

    def split(x):
        return None if x is None else x[:n0].reshape((n0 // nc, nc) + x.shape[1:])

    out = lax.map(lambda a: run(*a), tuple(split(x) for x in xs))
    parts = [o.reshape((n0,) + o.shape[2:]) for o in out]
    if n0 < N:
        rest = run(*(None if x is None else x[n0:] for x in xs))
        parts = [jnp.concatenate([o, r]) for o, r in zip(parts, rest, strict=True)]
    return type(out)(*parts)


def _in_chunks(core, big, log_pi0, log_trans, log_lik, lengths, mask):
    """``core(log_pi0 (N, K), log_trans, log_lik, lengths, mask)`` on the whole batch, or over
    chunks (:func:`_map_chunks`) when ``big`` (it forms an ``(N, T-1, K, K)`` array) and the batch
    makes at least 2 chunks."""
    N, T, K = log_lik.shape
    nc = _chunk_size(N, T, K) if big else None
    if nc is None:
        return core(log_pi0, log_trans, log_lik, lengths, mask)
    return _map_chunks(core, nc, log_pi0, log_trans, log_lik, lengths, mask)
