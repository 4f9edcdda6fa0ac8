"""Sequential message passing over a discrete chain with (optionally) time-varying transitions.

Notation for one sequence (``K`` states, ``T`` steps):

- ``log_pi0 (K,)``: ``log p(z_0)``.
- ``log_trans (K, K)`` (stationary) or ``(T-1, K, K)``: ``log_trans[t, i, j] = log p(z_{t+1}=j |
  z_t=i)``; row = from, column = to, each row log-normalised.
- ``log_lik (T, K)``: ``log_lik[t, k] = log p(y_t | z_t=k, ...)``.
- ``mask (T,)`` bool, optional: ``False`` marks a missing observation: its likelihood is dropped
  but the chain still propagates through the step.
- ``length`` int, optional: steps ``t >= length`` are padding. They contribute nothing: the log
  marginal is that of the truncated sequence, smoothed / pairwise marginals are exactly 0 there,
  ``log_filtered`` is ``-inf`` there and Viterbi / sampled paths are ``-1`` there.

Algorithm (scaled forward-backward). Each step's likelihood is shifted by its max,
``phi[t] = exp(log_lik[t] - m[t])``, and ``A = exp(log_trans)`` is taken once, vectorised, before
the scans. Forward: ``u_0 = pi0 * phi_0``, ``u_t = (alpha_{t-1} @ A_{t-1}) * phi_t``,
``c_t = sum(u_t)``, ``alpha_t = u_t / c_t = p(z_t | y_{0:t})`` and
``log p(y_{0:T-1}) = sum_t (log c_t + m_t)``. Backward: ``beta_{T-1} = 1/K``,
``beta_t ∝ A_t @ (phi_{t+1} * beta_{t+1})`` normalised to sum 1 at every step (so it neither
under- nor overflows). Then ``smoothed_t ∝ alpha_t * beta_t`` and
``pairwise_t[i, j] ∝ alpha_t[i] A_t[i, j] phi_{t+1}[j] beta_{t+1}[j]``, each normalised, computed
vectorised after the scans. This equals the log-space recursion exactly (up to rounding): every
quantity in the scans is a normalised probability vector (the one limit of probability space: a
filtered probability below ~1e-308 relative to the step's total becomes exactly 0, i.e. -inf in
``log_filtered``). Viterbi runs in log space (max-plus), and sampling draws backwards from
``alpha_t[i] A_t[i, z_{t+1}]``. Gradients of ``log_marginal`` are reverse-mode autodiff through
the scaled forward scan; ``d log p(y) / d log_lik = smoothed`` and ``d / d log_trans = pairwise``.

Padded steps and missing observations may hold anything in ``log_lik`` / ``log_trans`` (NaN
included: the outputs are unaffected). With NaN or inf padding, the gradient w.r.t. those padded
``log_trans`` entries themselves is NaN (it is 0 for finite padding); nothing else is affected.
If an observed step has every state at ``-inf`` (rejected by the value checks, possible only
under ``jit``) ``log_marginal`` is ``-inf``.

Performance notes (measured on the 2-core CPU, see benchmarks/README.md): probability space
with per-step rescaling instead of ``logsumexp`` in the scan; ``exp(log_trans)`` once,
vectorised, outside the scans; matrix-vector products written as broadcast-multiply-sum (fused
by XLA; faster than ``dot`` at K <= 10); the batch is native (each scan step works on ``(N, K)``
arrays) and time-varying transitions stay batch-major, sliced per step with a dynamic slice
(2x faster at N*T = 1e5 than ``vmap`` over ``lax.scan``, which transposes ``(N, T-1, K, K)``
and, with ``unroll``, copies it again); pairwise marginals are one vectorised pass after the
scans; ``unroll`` 1..8 was within noise, 4 is kept. Large batches run as a ``lax.map`` over
chunks of sequences whose ``(n, T-1, K, K)`` working set is ~4 MiB (``CHUNK_BYTES``; static
choice from the shapes), which keeps the cost per step flat from N*T = 1e5 to 1e6 (1.7-2.5x
faster there); small batches (the EM's 10 x 250) are one piece, unchanged. The single-sequence
functions run the batched kernel on a batch of one.
"""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

from .validation import check_batch, check_sequence

UNROLL = 4  # lax.scan unroll, measured fastest on the 2-core CPU (benchmarks/README.md)


class FilterResult(NamedTuple):
    """``log_marginal ()``: ``log p(y)``; ``log_filtered (T, K)``: ``log p(z_t | y_{0:t})``.

    Batched functions add a leading ``N`` axis to both.
    """

    log_marginal: jax.Array
    log_filtered: jax.Array


class Posterior(NamedTuple):
    """Smoother output for one sequence (batched functions add a leading ``N`` axis).

    - ``log_marginal ()``: ``log p(y)``.
    - ``log_filtered (T, K)``: ``log p(z_t | y_{0:t})``.
    - ``smoothed (T, K)``: ``p(z_t | y)`` (probabilities, not logs).
    - ``pairwise (T-1, K, K)``: ``p(z_t=i, z_{t+1}=j | y)``; ``(K, K)`` (sum over t) when
      ``sum_pairwise=True``.
    """

    log_marginal: jax.Array
    log_filtered: jax.Array
    smoothed: jax.Array
    pairwise: jax.Array


# =========================================================================== kernels (no checks)


def _prepare(log_lik, mask, length):
    """``valid (T,)`` (t < length) and ``ll (T, K)`` (0 at missing / padded steps)."""
    T = log_lik.shape[0]
    valid = jnp.ones((T,), bool) if length is None else jnp.arange(T) < length
    observed = valid if mask is None else valid & mask
    return valid, jnp.where(observed[:, None], log_lik, 0.0)


def _neutral_padding(log_trans, valid):
    """Time-varying ``log_trans (T-1, K, K)`` with padded transitions set to 0 (all-ones)."""
    return jnp.where(valid[1:, None, None], log_trans, 0.0)


def _scaled_likelihoods(ll):
    """``ll (T, K)`` -> ``phi (T, K)`` with max 1 per step, ``m (T,)`` the shifts."""
    m = lax.stop_gradient(jnp.max(ll, axis=-1))
    m = jnp.where(jnp.isfinite(m), m, 0.0)
    return jnp.exp(ll - m[:, None]), m


def _normalise(x, axes):
    s = jnp.sum(x, axis=axes, keepdims=True)
    return x / jnp.where(s > 0, s, 1.0)


def _at(A, t):
    """``A[:, t]`` for ``A (N, T-1, K, K)`` (a dynamic slice, no transpose), or stationary ``A``."""
    return A if A.ndim == 2 else lax.dynamic_index_in_dim(A, t, 1, keepdims=False)


def _forward(pi0, A, phi, valid, unroll):
    """Scaled forward pass over a batch.

    ``pi0 (N, K)``, ``A (K, K)`` or ``(N, T-1, K, K)``, ``phi (N, T, K)``, ``valid (N, T)`` or
    None. Time-varying ``A`` stays batch-major and is sliced per step (measured faster than
    transposing it to time-major for ``lax.scan``'s ``xs``); at padded steps it is replaced by an
    all-ones matrix inside the scan body (so padded entries never reach the live recursion).

    Returns ``alpha (N, T, K)`` (filtered probabilities) and ``c (N, T)`` (step normalisers).
    """

    def normalise(u):
        c = jnp.sum(u, axis=-1)
        return u / jnp.where(c > 0, c, 1.0)[:, None], c

    a0, c0 = normalise(pi0 * phi[:, 0])
    if phi.shape[1] == 1:
        return a0[:, None], c0[:, None]
    tv = A.ndim == 4
    phi_tm = jnp.swapaxes(phi, 0, 1)[1:]  # (T-1, N, K), small
    v_tm = None if (valid is None or not tv) else jnp.swapaxes(valid, 0, 1)[1:]

    def step(a, x):
        t, phi_t, v_t = x
        A_t = _at(A, t)
        if v_t is not None:
            A_t = jnp.where(v_t[:, None, None], A_t, 1.0)
        pred = jnp.sum(a[:, :, None] * A_t, axis=1)  # (N, K): a @ A_t, fused
        a, c = normalise(pred * phi_t)
        return a, (a, c)

    T = phi.shape[1]
    _, (alpha, c) = lax.scan(step, a0, (jnp.arange(T - 1), phi_tm, v_tm), unroll=unroll)
    alpha = jnp.concatenate([a0[:, None], jnp.swapaxes(alpha, 0, 1)], axis=1)
    return alpha, jnp.concatenate([c0[:, None], c.T], axis=1)


def _backward(A, phi, valid, unroll):
    """Self-normalised backward pass over a batch. ``A (K, K)`` or ``(N, T-1, K, K)``,
    ``phi (N, T, K)``, ``valid (N, T)`` or None. Returns ``beta (N, T, K)``, each vector summing
    to 1, uniform for ``t >= length - 1``.
    """
    N, T, K = phi.shape
    uniform = jnp.full((N, K), 1.0 / K, phi.dtype)
    if T == 1:
        return uniform[:, None]
    phi_tm = jnp.swapaxes(phi, 0, 1)[1:]  # phi_{t+1} for t = 0..T-2
    # beta_t must be uniform iff t >= length-1 iff not valid[t+1]
    pad_tm = None if valid is None else ~jnp.swapaxes(valid, 0, 1)[1:]

    def step(b_next, x):
        t, phi_next, pad_t = x
        b = jnp.sum(_at(A, t) * (phi_next * b_next)[:, None, :], axis=-1)  # A_t @ v, fused
        s = jnp.sum(b, axis=-1, keepdims=True)
        b = b / jnp.where(s > 0, s, 1.0)
        if pad_t is not None:
            b = jnp.where(pad_t[:, None], uniform, b)
        return b, b

    _, beta = lax.scan(
        step, uniform, (jnp.arange(T - 1), phi_tm, pad_tm), reverse=True, unroll=unroll
    )
    return jnp.concatenate([jnp.swapaxes(beta, 0, 1), uniform[:, None]], axis=1)


def _prepare_batch(log_lik, mask, lengths):
    """``valid (N, T)`` or None, ``ll (N, T, K)`` with 0 at missing / padded steps."""
    N, T, _ = log_lik.shape
    valid = None if lengths is None else jnp.arange(T)[None, :] < lengths[:, None]
    observed = valid if mask is None else (mask if valid is None else valid & mask)
    ll = log_lik if observed is None else jnp.where(observed[..., None], log_lik, 0.0)
    return valid, ll


def _scaled_batch(ll):
    """``ll (N, T, K)`` -> ``phi (N, T, K)`` with max 1 per step and shifts ``m (N, T)``."""
    m = lax.stop_gradient(jnp.max(ll, axis=-1))
    m = jnp.where(jnp.isfinite(m), m, 0.0)
    return jnp.exp(ll - m[..., None]), m


def _log_marginal(c, m, valid):
    terms = jnp.log(c) + m
    return jnp.sum(terms if valid is None else jnp.where(valid, terms, 0.0), axis=-1)


def _mask_steps(x, valid, fill):
    return x if valid is None else jnp.where(valid[..., None], x, fill)


# Large batches are processed in chunks of sequences (``lax.map``) so that each chunk's
# ``(n, T-1, K, K)`` working set is about CHUNK_BYTES: small enough to stay in cache between the
# passes and to come from XLA's reused temporaries instead of freshly mapped (page-faulted) memory.
# Measured on the 2-core CPU (benchmarks/README.md): 1.7-2x faster at N*T = 1e5-1e6, and chunking
# a batch that already fits costs ~2x per step (the chunk loop), hence the threshold of 2 chunks.
CHUNK_BYTES = 4 * 2**20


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


def filter_batch_kernel(log_pi0, log_trans, log_lik, lengths=None, mask=None, unroll=UNROLL):
    """Unchecked batched forward filter (see :func:`filter_batch`); jit-friendly fast path."""
    log_pi0 = _broadcast_pi0(log_pi0, log_lik)
    N, T, K = log_lik.shape
    nc = _chunk_size(N, T, K) if log_trans.ndim == 4 else None
    core = partial(_filter_core, unroll=unroll)
    if nc is None:
        return core(log_pi0, log_trans, log_lik, lengths, mask)
    return _map_chunks(core, nc, log_pi0, log_trans, log_lik, lengths, mask)


def _filter_core(log_pi0, log_trans, log_lik, lengths, mask, unroll):
    valid, ll = _prepare_batch(log_lik, mask, lengths)
    phi, m = _scaled_batch(ll)
    alpha, c = _forward(jnp.exp(log_pi0), jnp.exp(log_trans), phi, valid, unroll)
    return FilterResult(_log_marginal(c, m, valid), _mask_steps(jnp.log(alpha), valid, -jnp.inf))


def smoother_batch_kernel(
    log_pi0, log_trans, log_lik, lengths=None, mask=None, sum_pairwise=False, unroll=UNROLL
):
    """Unchecked batched smoother (see :func:`smoother_batch`); the E-step's jit-friendly path."""
    log_pi0 = _broadcast_pi0(log_pi0, log_lik)
    N, T, K = log_lik.shape
    big = log_trans.ndim == 4 or not sum_pairwise  # an (N, T-1, K, K) array is formed
    nc = _chunk_size(N, T, K) if big else None
    core = partial(_smoother_core, sum_pairwise=sum_pairwise, unroll=unroll)
    if nc is None:
        return core(log_pi0, log_trans, log_lik, lengths, mask)
    return _map_chunks(core, nc, log_pi0, log_trans, log_lik, lengths, mask)


def _smoother_core(log_pi0, log_trans, log_lik, lengths, mask, sum_pairwise, unroll):
    valid, ll = _prepare_batch(log_lik, mask, lengths)
    phi, m = _scaled_batch(ll)
    A = jnp.exp(log_trans)
    alpha, c = _forward(jnp.exp(log_pi0), A, phi, valid, unroll)
    beta = _backward(A, phi, valid, unroll)
    log_marginal = _log_marginal(c, m, valid)
    log_filtered = _mask_steps(jnp.log(alpha), valid, -jnp.inf)
    smoothed = _mask_steps(_normalise(alpha * beta, -1), valid, 0.0)
    v = (phi * beta)[:, 1:]  # (N, T-1, K)
    a = alpha[:, :-1]  # (N, T-1, K)
    pair_valid = None if valid is None else valid[:, 1:]  # t -> t+1 is real iff t+1 < length
    if sum_pairwise and A.ndim == 2:
        # sum_t a_t[i] A[i,j] v_t[j] / Z_t with Z_t = a_t @ A @ v_t: no (N, T-1, K, K) array.
        Z = jnp.sum(a * (v @ A.T), axis=-1)
        w = 1.0 / jnp.where(Z > 0, Z, 1.0)
        w = w if pair_valid is None else jnp.where(pair_valid, w, 0.0)
        pairwise = A * jnp.einsum("nti,ntj->nij", a * w[..., None], v)
    else:
        At = A if A.ndim == 4 else A[None, None]
        pw = _normalise(a[..., :, None] * At * v[..., None, :], (-2, -1))
        if pair_valid is not None:
            pw = jnp.where(pair_valid[..., None, None], pw, 0.0)
        pairwise = jnp.sum(pw, axis=1) if sum_pairwise else pw
    return Posterior(log_marginal, log_filtered, smoothed, pairwise)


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


def filter_kernel(log_pi0, log_trans, log_lik, mask=None, length=None, unroll=UNROLL):
    """Unchecked forward filter for one sequence (see :func:`forward_filter`)."""
    return _one(filter_batch_kernel, log_pi0, log_trans, log_lik, mask, length, unroll=unroll)


def smoother_kernel(
    log_pi0, log_trans, log_lik, mask=None, length=None, sum_pairwise=False, unroll=UNROLL
):
    """Unchecked forward-backward smoother for one sequence (see :func:`smoother`)."""
    return _one(
        smoother_batch_kernel,
        log_pi0,
        log_trans,
        log_lik,
        mask,
        length,
        sum_pairwise=sum_pairwise,
        unroll=unroll,
    )


def viterbi_kernel(log_pi0, log_trans, log_lik, mask=None, length=None):
    """Unchecked Viterbi for one sequence (see :func:`viterbi`)."""
    T, K = log_lik.shape
    if log_trans.ndim == 2:
        log_trans = jnp.broadcast_to(log_trans, (T - 1, K, K))
    valid, ll = _prepare(log_lik, mask, length)
    log_trans = _neutral_padding(log_trans, valid)  # neutral for max-product as well

    def fwd(delta, x):
        lt, ll_t = x
        scores = delta[:, None] + lt  # (from, to)
        return jnp.max(scores, axis=0) + ll_t, jnp.argmax(scores, axis=0)

    delta, ptrs = lax.scan(fwd, log_pi0 + ll[0], (log_trans, ll[1:]))
    z_last = jnp.argmax(delta)

    def back(z_next, ptr):
        z = ptr[z_next]
        return z, z

    _, path = lax.scan(back, z_last, ptrs, reverse=True)
    path = jnp.concatenate([path, z_last[None]]).astype(jnp.int32)
    return jnp.where(valid, path, -1)


def sample_kernel(key, log_pi0, log_trans, log_lik, mask=None, length=None, num_samples=None):
    """Unchecked forward-filter-backward-sample for one sequence (see :func:`sample_posterior`)."""
    T, K = log_lik.shape
    if log_trans.ndim == 2:
        log_trans = jnp.broadcast_to(log_trans, (T - 1, K, K))
    valid, ll = _prepare(log_lik, mask, length)
    log_trans = _neutral_padding(log_trans, valid)
    phi, _ = _scaled_likelihoods(ll)
    alpha, _ = _forward(jnp.exp(log_pi0)[None], jnp.exp(log_trans)[None], phi[None], None, UNROLL)
    log_alpha = jnp.log(alpha[0])

    def one(key):
        keys = jax.random.split(key, T)
        z_last = jax.random.categorical(keys[-1], log_alpha[-1])

        def back(z_next, x):
            la, lt, k = x
            z = jax.random.categorical(k, la + lt[:, z_next])
            return z, z

        _, path = lax.scan(back, z_last, (log_alpha[:-1], log_trans, keys[:-1]), reverse=True)
        path = jnp.concatenate([path, z_last[None]]).astype(jnp.int32)
        return jnp.where(valid, path, -1)

    if num_samples is None:
        return one(key)
    return jax.vmap(one)(jax.random.split(key, num_samples))


# =========================================================================== public API


@partial(jax.jit, static_argnames=("sum_pairwise",))
def _smoother_jit(log_pi0, log_trans, log_lik, mask, length, sum_pairwise):
    return smoother_kernel(log_pi0, log_trans, log_lik, mask, length, sum_pairwise)


@jax.jit
def _filter_jit(log_pi0, log_trans, log_lik, mask, length):
    return filter_kernel(log_pi0, log_trans, log_lik, mask, length)


def forward_filter(log_pi0, log_trans, log_lik, mask=None, length=None) -> FilterResult:
    """Forward filter (scaled, probability space; see module docstring).

    Args:
      log_pi0: ``(K,)`` log initial distribution.
      log_trans: ``(K, K)`` or ``(T-1, K, K)``; ``log_trans[t]`` is the step t -> t+1.
      log_lik: ``(T, K)`` per-state log-likelihoods; ``-inf`` allowed, NaN never.
      mask: optional ``(T,)`` bool; ``False`` = missing observation (no likelihood).
      length: optional int in ``[1, T]``; steps ``t >= length`` are padding.

    Returns:
      ``FilterResult(log_marginal (), log_filtered (T, K))``.
    """
    args = check_sequence(log_pi0, log_trans, log_lik, mask, length)
    return _filter_jit(*args)


def smoother(
    log_pi0, log_trans, log_lik, mask=None, length=None, *, sum_pairwise=False
) -> Posterior:
    """Forward-backward smoother with pairwise marginals (arguments as :func:`forward_filter`).

    Returns ``Posterior(log_marginal (), log_filtered (T, K), smoothed (T, K),
    pairwise (T-1, K, K))``; with ``sum_pairwise=True`` the pairwise field is the sum over t,
    ``(K, K)`` (expected transition counts for a stationary M-step; cheaper for a stationary
    ``log_trans`` since no ``(T-1, K, K)`` array is formed).
    """
    args = check_sequence(log_pi0, log_trans, log_lik, mask, length)
    return _smoother_jit(*args, sum_pairwise=sum_pairwise)


def backward_messages(log_trans, log_lik, mask=None, length=None) -> jax.Array:
    """Normalised backward messages ``log beta (T, K)``.

    ``beta_t(k) ∝ p(y_{t+1:T-1} | z_t = k)``, normalised so that ``logsumexp(log_beta[t]) = 0``
    (``log beta_{T-1}`` and every padded step are ``-log K``).
    """
    K = jnp.shape(log_lik)[-1]
    lp0 = jnp.full((K,), -jnp.log(K)) if K else jnp.zeros((0,))
    _, log_trans, log_lik, mask, length = check_sequence(lp0, log_trans, log_lik, mask, length)
    return _backward_jit(log_trans, log_lik, mask, length)


@jax.jit
def _backward_jit(log_trans, log_lik, mask, length):
    valid, ll = _prepare_batch(
        log_lik[None],
        None if mask is None else mask[None],
        None if length is None else length[None],
    )
    phi, _ = _scaled_batch(ll)
    lt = log_trans if log_trans.ndim == 2 else log_trans[None]
    return jnp.log(_backward(jnp.exp(lt), phi, valid, UNROLL)[0])


def viterbi(log_pi0, log_trans, log_lik, mask=None, length=None) -> jax.Array:
    """Most likely state path ``argmax_z p(z | y)``, ``(T,)`` int32 (``-1`` at padded steps).

    Max-plus recursion in log space; ties go to the lowest state index.
    """
    args = check_sequence(log_pi0, log_trans, log_lik, mask, length)
    return _viterbi_jit(*args)


_viterbi_jit = jax.jit(viterbi_kernel)


def sample_posterior(
    key, log_pi0, log_trans, log_lik, mask=None, length=None, num_samples=None
) -> jax.Array:
    """Posterior state paths by forward-filter-backward-sample.

    Draws ``z_{T-1} ~ p(z_{T-1} | y)`` then ``z_t ~ p(z_t | z_{t+1}, y_{0:t}) ∝ alpha_t[i]
    A_t[i, z_{t+1}]``. Returns ``(T,)`` int32, or ``(num_samples, T)``; ``-1`` at padded steps.
    """
    args = check_sequence(log_pi0, log_trans, log_lik, mask, length)
    if num_samples is not None and (int(num_samples) != num_samples or num_samples < 1):
        raise ValueError(f"num_samples: expected a positive int or None; got {num_samples!r}")
    return _sample_jit(key, *args, num_samples=num_samples)


_sample_jit = jax.jit(sample_kernel, static_argnames=("num_samples",))


# --------------------------------------------------------------------------- online update


def filter_step(log_belief, log_trans_t, log_lik_t):
    """One online filter update: predict with the transition, then condition on the likelihood.

    Args:
      log_belief: ``(K,)`` ``log p(z_{t-1} | y_{0:t-1})``.
      log_trans_t: ``(K, K)`` ``log p(z_t = j | z_{t-1} = i)`` (the transition *into* step t).
      log_lik_t: ``(K,)`` ``log p(y_t | z_t)``.

    Returns:
      ``(log_normaliser (), new_log_belief (K,))`` with ``log_normaliser = log p(y_t | y_{0:t-1})``
      and ``new_log_belief = log p(z_t | y_{0:t})``. Start a sequence with :func:`filter_start`;
      :func:`filter_start` then repeated :func:`filter_step` reproduces :func:`forward_filter`.
    """
    log_belief = jnp.asarray(log_belief)
    K = log_belief.shape[-1] if log_belief.ndim else 0
    _check_step_shapes(log_belief, log_trans_t, log_lik_t, K)
    pred = jax.nn.logsumexp(log_belief[:, None] + log_trans_t, axis=0)
    return _condition(pred, jnp.asarray(log_lik_t))


def filter_start(log_pi0, log_lik_0):
    """First online update (no transition): ``(log p(y_0), log p(z_0 | y_0))``."""
    log_pi0 = jnp.asarray(log_pi0)
    K = log_pi0.shape[-1] if log_pi0.ndim else 0
    _check_step_shapes(log_pi0, None, log_lik_0, K, first="log_pi0")
    return _condition(log_pi0, jnp.asarray(log_lik_0))


def _condition(log_pred, log_lik_t):
    u = log_pred + log_lik_t
    log_norm = jax.nn.logsumexp(u)
    return log_norm, u - log_norm


def _check_step_shapes(first_arr, log_trans_t, log_lik_t, K, first="log_belief"):
    if first_arr.ndim != 1 or K < 1:
        raise ValueError(f"{first}: expected shape (K,); got {tuple(first_arr.shape)}")
    if log_trans_t is not None and jnp.shape(log_trans_t) != (K, K):
        raise ValueError(
            f"log_trans_t: expected shape (K, K) with K={K}; got {tuple(jnp.shape(log_trans_t))}"
        )
    if jnp.shape(log_lik_t) != (K,):
        raise ValueError(
            f"log_lik_t: expected shape (K,) with K={K}; got {tuple(jnp.shape(log_lik_t))}"
        )


# =========================================================================== batches


def _broadcast_pi0(log_pi0, log_lik):
    return jnp.broadcast_to(log_pi0, log_lik.shape[:1] + log_pi0.shape[-1:])


@partial(jax.jit, static_argnames=("sum_pairwise",))
def _smoother_batch_jit(log_pi0, log_trans, log_lik, lengths, mask, sum_pairwise):
    lp = _broadcast_pi0(log_pi0, log_lik)
    return smoother_batch_kernel(lp, log_trans, log_lik, lengths, mask, sum_pairwise)


@jax.jit
def _filter_batch_jit(log_pi0, log_trans, log_lik, lengths, mask):
    return filter_batch_kernel(_broadcast_pi0(log_pi0, log_lik), log_trans, log_lik, lengths, mask)


@jax.jit
def _viterbi_batch_jit(log_pi0, log_trans, log_lik, lengths, mask):
    axes = (
        0 if log_pi0.ndim == 2 else None,
        0 if log_trans.ndim == 4 else None,
        0,
        None if mask is None else 0,
        None if lengths is None else 0,
    )
    return jax.vmap(viterbi_kernel, in_axes=axes)(log_pi0, log_trans, log_lik, mask, lengths)


def smoother_batch(
    log_pi0, log_trans, log_lik, lengths=None, mask=None, *, sum_pairwise=False
) -> Posterior:
    """Smoother over a padded batch of sequences (the EM E-step); jittable, one fused program.

    Args:
      log_pi0: ``(K,)`` shared or ``(N, K)``.
      log_trans: ``(K, K)`` shared stationary or ``(N, T-1, K, K)`` time-varying.
      log_lik: ``(N, T, K)``.
      lengths: optional ``(N,)`` int in ``[1, T]``; steps ``t >= lengths[n]`` are padding and
        contribute nothing (smoothed / pairwise exactly 0 there, so sufficient statistics can be
        summed over the padded arrays).
      mask: optional ``(N, T)`` bool, ``False`` = missing observation.
      sum_pairwise: if True, ``pairwise`` is summed over t: ``(N, K, K)``.

    Returns:
      ``Posterior(log_marginal (N,), log_filtered (N, T, K), smoothed (N, T, K),
      pairwise (N, T-1, K, K) or (N, K, K))``.
    """
    args = check_batch(log_pi0, log_trans, log_lik, lengths, mask)
    return _smoother_batch_jit(*args, sum_pairwise=sum_pairwise)


def filter_batch(log_pi0, log_trans, log_lik, lengths=None, mask=None) -> FilterResult:
    """Forward filter over a padded batch (arguments as :func:`smoother_batch`).

    Returns ``FilterResult(log_marginal (N,), log_filtered (N, T, K))``.
    """
    args = check_batch(log_pi0, log_trans, log_lik, lengths, mask)
    return _filter_batch_jit(*args)


def viterbi_batch(log_pi0, log_trans, log_lik, lengths=None, mask=None) -> jax.Array:
    """Viterbi paths over a padded batch, ``(N, T)`` int32, ``-1`` at padded steps."""
    args = check_batch(log_pi0, log_trans, log_lik, lengths, mask)
    return _viterbi_batch_jit(*args)
