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

Algorithm (log-space forward, probability-space backward over smoothed marginals). The step
matrices ``B_t[i, j] = log_trans_t[i, j] + log_lik_{t+1}[j]`` are formed once, vectorised.
Forward, in log space: ``pred_{t+1}[j] = logsumexp_i (la_t[i] + B_t[i, j])``, each column shifted
by its own max, then ``la_{t+1} = pred_{t+1} - mu_{t+1}`` with ``mu = max_j pred`` (so
``log p(y_{0:t}, z_t) = la_t + sum_{s <= t} mu_s``, ``log_filtered_t = la_t - logsumexp(la_t)``,
``log p(y) = sum_t mu_t + logsumexp(la_{T-1})``). Every term of a column is exponentiated
relative to that column's largest term, so nothing that matters at 1e-16 relative precision can
underflow: the filter is exact for any contrast (transitions or filtered probabilities far below
1e-308, log-likelihoods of -1e4). Backward, in probability space: the forward step's normalised
exponentials are the conditionals ``C_t[i, j] = p(z_t = i | z_{t+1} = j, y_{0:t})``; the smoothed
marginals follow from ``smoothed_{T-1} = filtered_{T-1}``, ``smoothed_t = C_t @ smoothed_{t+1}``,
and ``pairwise_t[i, j] = C_t[i, j] smoothed_{t+1}[j]``. That is exact too: these are absolute
probabilities and each ``C_t`` is column-stochastic, so an underflow loses less than 1e-308 of a
distribution that sums to 1 and no error grows. Viterbi runs in log space (max-plus) and sampling
draws backwards from ``la_t[i] + log_trans_t[i, z_{t+1}]``. Gradients of ``log_marginal`` are
reverse-mode autodiff through the log-space forward scan (max shifts are constants, ``log 0`` is
guarded so impossible states get zero rather than NaN gradients); ``d log p(y) / d log_lik =
smoothed`` and ``d / d log_trans = pairwise``.

Why not the scaled probability-space forward-backward (``alpha_t ∝ (alpha_{t-1} @
exp(log_trans)) * exp(log_lik_t - max)``, used here before): it is not exact. ``exp(log_trans)``
is 0 below ~1e-308 (log-prob -745), so when every path that explains the data crosses such a
transition (a near-deterministic model, e.g. a bouncing ball with 1e-16 process noise) it gives
``log_marginal = -inf`` and all-zero marginals. Worse, a filtered probability below ~1e-308 is
dropped although later data can make it dominant: the result is finite and wrong (-1200 instead
of -800 in tests/test_inference_underflow.py). Rescaling the combined matrix ``M_t = exp(B_t -
max B_t)`` fixes the first case but not the second, since ``alpha_t[i] * M_t[i, j]`` still
underflows with ``alpha_t[i]``; only log space for the forward recursion is exact.

Padded steps and missing observations may hold anything in ``log_lik`` / ``log_trans`` (NaN
included: the outputs, and the gradients, are unaffected; gradients w.r.t. padded entries are 0).
If an observed step has every state at ``-inf`` (rejected by the value checks, possible only
under ``jit``) ``log_marginal`` is ``-inf``.

Performance notes (measured on the 2-core CPU, see benchmarks/README.md). Inside the kernels
arrays are time-major, state-major and batch-minor (``(T-1, K, K, N)`` step matrices fed to the
scans as ``xs``, reductions over states on major axes). In the forward step ``exp`` and ``log``
run on flat, materialised copies (``_flat``): XLA's CPU backend vectorises them only along a long
minor axis, ~4x cheaper per element than on ``(K, K, N)`` blocks. The forward scan emits ``C_t``,
so the smoother needs no second ``exp`` pass; the backward scan is a plain multiply-sum. ``unroll``
1 is fastest (2 to 8 were 5-20 % slower). Large batches run as a ``lax.map`` over chunks of
sequences whose ``(n, T-1, K, K)`` working set is ~4 MiB (``CHUNK_BYTES``; static choice from the
shapes), which keeps the cost per step flat from N*T = 1e5 to 1e6; small batches (the EM's
10 x 250) are one piece. The single-sequence functions run the batched kernel on a batch of one.
"""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

from .validation import check_batch, check_sequence

UNROLL = 1  # lax.scan unroll, measured fastest on the 2-core CPU (benchmarks/README.md)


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


def _normalise(x, axes):
    s = jnp.sum(x, axis=axes, keepdims=True)
    return x / jnp.where(s > 0, s, 1.0)


def _shift(x, axis):
    """``max`` over ``axis`` (keepdims, no gradient), 0 where it is not finite: a safe exp shift."""
    m = lax.stop_gradient(jnp.max(x, axis=axis, keepdims=True))
    return jnp.where(jnp.isfinite(m), m, 0.0)


def _flat(f, x):
    """``f(x)`` (elementwise) on a flat, materialised copy of ``x``. XLA's CPU backend vectorises
    ``exp`` / ``log`` only along a long minor axis: on ``(K, K, N)`` blocks they cost ~5 ns per
    element, flat ~1.5 ns (benchmarks/README.md)."""
    y = lax.optimization_barrier(x.reshape(-1))
    return lax.optimization_barrier(f(y)).reshape(x.shape)


def _safe_log(s):
    """``log s`` for ``s >= 0``; ``-inf`` at 0 with a zero (not NaN) gradient there."""
    pos = s > 0
    return jnp.where(pos, jnp.log(jnp.where(pos, s, 1.0)), -jnp.inf)


def _lse(x, axis, flat=False):
    """``logsumexp`` over one ``axis`` (dropped); ``-inf`` where every entry is, NaN-free grads.
    ``flat``: exp / log via :func:`_flat` (for the small per-step blocks inside the scans; on
    whole arrays the fused form is faster)."""
    m = _shift(x, axis)
    ex, lg = (partial(_flat, jnp.exp), partial(_flat, _safe_log)) if flat else (jnp.exp, _safe_log)
    return lg(jnp.sum(ex(x - m), axis=axis)) + jnp.squeeze(m, axis)  # the sum is >= 1 or 0


# Inside the kernels arrays are time-major, state-major, batch-minor: ``ll (T, K, N)``,
# ``la (T, K, N)``, step matrices ``(T-1, K, K, N)``, so that the per-step ``(K, K, N)`` blocks
# are contiguous ``xs`` slices and every reduction over states is over a major axis.


def _prepare_tm(log_lik, mask, lengths):
    """``valid (N, T)`` or None and ``ll (T, K, N)`` (0 at missing / padded steps)."""
    valid, ll = _prepare_batch(log_lik, mask, lengths)
    return valid, jnp.transpose(ll, (1, 2, 0))


def _step_matrices(log_trans, ll, valid):
    """``B[t, i, j, n] = log_trans[n, t, i, j] + ll[t+1, j, n]``, ``(T-1, K, K, N)``, in one
    vectorised pass; at padded steps (``t+1 >= length``) all 0 (neutral; NaN padding dropped).
    A stationary ``log_trans (K, K)`` is returned as is (the sum is formed per step instead).
    """
    if log_trans.ndim == 2:
        return log_trans
    lt = jnp.transpose(log_trans, (1, 2, 3, 0))
    if valid is not None:
        lt = jnp.where(valid.T[1:, None, None, :], lt, 0.0)
    return lt + ll[1:, None]


def _step_matrix(B, x):
    """The ``(K, K, N)`` step matrix from a scan slice: ``x`` is ``B_t``, or ``ll_{t+1} (K, N)``
    for a stationary ``B (K, K)``."""
    return B[:, :, None] + x[None] if B.ndim == 2 else x


def _step_xs(B, ll):
    """The scans' ``xs``: ``B (T-1, K, K, N)``, or ``ll[1:] (T-1, K, N)`` for a stationary ``B``."""
    return ll[1:] if B.ndim == 2 else B


def _log_forward(log_pi0, B, ll, unroll, conditionals=False):
    """Log-space forward pass: ``pred_t[j] = logsumexp_i (la_{t-1}[i] + B_{t-1}[i, j])``, shifted
    per column by its max (exact: nothing underflows that matters at 1e-16).

    ``log_pi0 (K, N)``, ``B`` from :func:`_step_matrices`, ``ll (T, K, N)``. Returns ``la
    (T, K, N)`` with max 0 per step and the shifts ``mu (T, N)``:
    ``log p(y_{0:t}, z_t) = la_t + sum_{s <= t} mu_s``. With ``conditionals``, also the step's
    exponentials ``E (T-1, K, K, N)`` and their column sums ``S (T-1, K, N)``: ``E_t[i, j] / S_t[j]
    = p(z_t = i | z_{t+1} = j, y_{0:t})`` (``S_t[j] >= 1``, or 0 for an impossible ``z_{t+1} = j``).
    """
    u0 = log_pi0 + ll[0]
    mu0 = _shift(u0, 0)
    la0 = u0 - mu0
    if ll.shape[0] == 1:
        K, N = ll.shape[1:]
        out = (la0[None], mu0, jnp.zeros((0, K, K, N), ll.dtype), jnp.zeros((0, K, N), ll.dtype))
        return out if conditionals else out[:2]

    def step(la, x):
        s = la[:, None, :] + _step_matrix(B, x)  # (K, K, N)
        m = _shift(s, 0)
        e = _flat(jnp.exp, s - m)
        S = jnp.sum(e, axis=0)  # >= 1, or 0 if z_{t+1} = j is impossible
        pred = _flat(_safe_log, S) + m[0]
        mu = _shift(pred, 0)
        la = pred - mu
        return la, (la, mu[0], e, S) if conditionals else (la, mu[0])

    _, out = lax.scan(step, la0, _step_xs(B, ll), unroll=unroll)
    la = jnp.concatenate([la0[None], out[0]])
    mu = jnp.concatenate([mu0, out[1]])
    return (la, mu, *out[2:]) if conditionals else (la, mu)


def _log_backward(B, ll, valid, unroll):
    """Log-space backward pass: ``lb_t[i] = logsumexp_j (B_t[i, j] + lb_{t+1}[j])``, max-normalised
    (max 0), ``(T, K, N)``; 0 (uniform) for ``t >= length - 1``. ``valid (N, T)`` or None.
    """
    T, K, N = ll.shape
    zero = jnp.zeros((K, N), ll.dtype)
    if T == 1:
        return zero[None]
    pad = None if valid is None else ~valid.T[1:]  # (T-1, N): t >= length - 1

    def step(lb_next, x):
        bx, pad_t = x
        lb = _lse(_step_matrix(B, bx) + lb_next[None], 1, flat=True)
        lb = lb - _shift(lb, 0)
        if pad_t is not None:
            lb = jnp.where(pad_t[None], zero, lb)
        return lb, lb

    _, lb = lax.scan(step, zero, (_step_xs(B, ll), pad), reverse=True, unroll=unroll)
    return jnp.concatenate([lb, zero[None]])


def _prepare_batch(log_lik, mask, lengths):
    """``valid (N, T)`` or None, ``ll (N, T, K)`` with 0 at missing / padded steps."""
    N, T, _ = log_lik.shape
    valid = None if lengths is None else jnp.arange(T)[None, :] < lengths[:, None]
    observed = valid if mask is None else (mask if valid is None else valid & mask)
    ll = log_lik if observed is None else jnp.where(observed[..., None], log_lik, 0.0)
    return valid, ll


def _batch_major(x):
    """``(T, K, N)`` -> ``(N, T, K)``."""
    return jnp.transpose(x, (2, 0, 1))


def _finite_or_zero(x):
    return jnp.where(jnp.isfinite(x), x, 0.0)


def _filter_outputs(la, mu, valid, lengths):
    """From :func:`_log_forward`'s output: ``log_marginal (N,)``, ``log_filtered (N, T, K)``
    (masked) and the same, time-major and unmasked, ``(T, K, N)``."""
    Z = _lse(la, 1)  # (T, N), in [0, log K] unless a step is impossible
    lf = la - _finite_or_zero(Z)[:, None]
    log_filtered = _mask_steps(_batch_major(lf), valid, -jnp.inf)
    if valid is None:
        return jnp.sum(mu, 0) + Z[-1], log_filtered, lf
    last = jnp.take_along_axis(Z, (lengths - 1)[None], axis=0)[0]
    return jnp.sum(jnp.where(valid.T, mu, 0.0), 0) + last, log_filtered, lf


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
    valid, ll = _prepare_tm(log_lik, mask, lengths)
    B = _step_matrices(log_trans, ll, valid)
    la, mu = _log_forward(log_pi0.T, B, ll, unroll)
    return FilterResult(*_filter_outputs(la, mu, valid, lengths)[:2])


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
    valid, ll = _prepare_tm(log_lik, mask, lengths)
    B = _step_matrices(log_trans, ll, valid)
    stationary_summed = B.ndim == 2 and sum_pairwise
    la, mu, *ES = _log_forward(log_pi0.T, B, ll, unroll, conditionals=not stationary_summed)
    log_marginal, log_filtered, lf = _filter_outputs(la, mu, valid, lengths)
    f = jnp.exp(lf)  # filtered probabilities (T, K, N)
    last = None if lengths is None else jnp.arange(ll.shape[0])[:, None] == lengths[None] - 1
    pv = None if valid is None else valid.T[1:, None, None, :]  # t -> t+1 is real
    if stationary_summed:  # no (T-1, K, K, N) array at all
        s, pairwise = _backward_summed(la, mu, B, ll, f, last, pv, unroll)
    else:
        E, S = ES
        s = _backward_smooth(E, S, f, last, unroll)
        pw = E * (s[1:] / jnp.where(S > 0, S, 1.0))[:, None]
        pw = pw if pv is None else jnp.where(pv, pw, 0.0)
        pairwise = jnp.sum(pw, 0) if sum_pairwise else jnp.transpose(pw, (3, 0, 1, 2))
    if sum_pairwise:
        pairwise = jnp.transpose(pairwise, (2, 0, 1))
    smoothed = _mask_steps(_batch_major(s), valid, 0.0)
    return Posterior(log_marginal, log_filtered, smoothed, pairwise)


def _conditionals(la_t, la_next, mu_next, B_t):
    """``C[i, j] = p(z_t = i | z_{t+1} = j, y_{0:t}) = exp(la_t[i] + B_t[i, j] - pred[j])``, with
    ``pred = la_next + mu_next`` the forward step's own ``logsumexp`` over i, so each column sums
    to 1 (0 for an impossible ``z_{t+1} = j``). ``la_t (K, N)``, ``B_t (K, K, N)``."""
    pred = _finite_or_zero(la_next + mu_next[None])
    return _flat(jnp.exp, la_t[:, None] + B_t - pred[None])


def _backward_smooth(E, S, f, last, unroll):
    """Smoothed marginals ``s (T, K, N)`` by ``s_t = C_t @ s_{t+1}`` with ``C_t = E_t / S_t`` (see
    :func:`_log_forward`), started from the filtered ``f_t`` at ``t = length - 1`` (``last
    (T, N)``; None: ``t = T-1``); garbage after ``length``.

    Probability space is exact here: every quantity is an absolute probability and each ``C_t``
    is column-stochastic, so an underflow costs at most ~1e-308 absolute.
    """

    def step(s_next, x):
        E_t, S_t, f_t, last_t = x
        s = jnp.sum(E_t * (s_next / jnp.where(S_t > 0, S_t, 1.0))[None], axis=1)
        s = s if last_t is None else jnp.where(last_t[None], f_t, s)
        return s, s

    xs = (E, S, f[:-1], None if last is None else last[:-1])
    _, s = lax.scan(step, f[-1], xs, reverse=True, unroll=unroll)
    return jnp.concatenate([s, f[-1:]])


def _backward_summed(la, mu, log_trans, ll, f, last, pv, unroll):
    """:func:`_backward_smooth` for a stationary ``log_trans (K, K)``, with ``C_t`` formed per step
    and the pairwise marginals summed in the carry: returns ``s (T, K, N)`` and ``(K, K, N)``."""
    K, N = ll.shape[1:]

    def step(carry, x):
        s_next, acc = carry
        la_t, la_n, mu_n, ll_n, f_t, last_t, pv_t = x
        C = _conditionals(la_t, la_n, mu_n, log_trans[..., None] + ll_n[None])
        pw = C * s_next[None]
        s = jnp.sum(pw, axis=1)
        s = s if last_t is None else jnp.where(last_t[None], f_t, s)
        acc = acc + (pw if pv_t is None else jnp.where(pv_t, pw, 0.0))
        return (s, acc), s

    skip = None if last is None else last[:-1]
    xs = (la[:-1], la[1:], mu[1:], ll[1:], f[:-1], skip, pv)
    init = (f[-1], jnp.zeros((K, K, N), f.dtype))
    (_, acc), s = lax.scan(step, init, xs, reverse=True, unroll=unroll)
    return jnp.concatenate([s, f[-1:]]), acc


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
    ll_tm = ll[:, :, None]  # (T, K, 1)
    B = _step_matrices(log_trans[None], ll_tm, None)
    log_alpha = _log_forward(log_pi0[:, None], B, ll_tm, UNROLL)[0][..., 0]  # max 0 per step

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
    """Forward filter (log space, exact for any contrast; see module docstring).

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
    valid, ll = _prepare_tm(
        log_lik[None],
        None if mask is None else mask[None],
        None if length is None else length[None],
    )
    B = _step_matrices(log_trans if log_trans.ndim == 2 else log_trans[None], ll, valid)
    lb = _log_backward(B, ll, valid, UNROLL)[..., 0]
    return lb - _lse(lb, -1)[:, None]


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
