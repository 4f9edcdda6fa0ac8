"""Sequential forward-backward (``lax.scan``) on padded batches, with time-varying transitions.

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

Batches add a leading ``N`` axis (``lengths (N,)``, ``mask (N, T)``); the single-sequence
kernels run the batched ones on a batch of one.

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
distribution that sums to 1 and no error grows. Gradients of ``log_marginal`` are reverse-mode
autodiff through the log-space forward scan (max shifts are constants, ``log 0`` is guarded so
impossible states get zero rather than NaN gradients); ``d log p(y) / d log_lik = smoothed`` and
``d / d log_trans = pairwise``.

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

Layout (the choices are measured in benchmarks/README.md). Arrays are time-major, state-major
and batch-minor (``(T-1, K, K, N)`` step matrices fed to the scans as ``xs``, reductions over
states on major axes; see :mod:`.batching`). In the forward step ``exp`` and ``log`` run on flat,
materialised copies (:func:`~.logspace._flat`), which XLA's CPU backend vectorises. The forward
scan emits ``C_t``, so the smoother needs no second ``exp`` pass; the backward scan is a plain
multiply-sum. Large batches run in chunks of sequences (:func:`~.batching._in_chunks`).
"""

# jaxtyping shape strings are not forward references (jaxtyping FAQ)
# ruff: noqa: F722

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax
from jaxtyping import Array, Bool, Float, Int

from .batching import (
    _batch_major,
    _broadcast_pi0,
    _in_chunks,
    _mask_steps,
    _neutral_padding,
    _one,
    _prepare_tm,
)
from .logspace import _finite_or_zero, _flat, _lse, _safe_log, _shift

UNROLL = 1  # lax.scan unroll, measured fastest on CPU (benchmarks/README.md)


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


def _step_matrices(log_trans, ll, valid):
    """``B[t, i, j, n] = log_trans[n, t, i, j] + ll[t+1, j, n]``, ``(T-1, K, K, N)``, in one
    vectorised pass; at padded steps (``t+1 >= length``) all 0 (neutral; NaN padding dropped).
    A stationary ``log_trans (K, K)`` is returned as is (the sum is formed per step instead).
    """
    if log_trans.ndim == 2:
        return log_trans
    lt = jnp.transpose(_neutral_padding(log_trans, valid), (1, 2, 3, 0))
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


def filter_batch_kernel(
    log_pi0: Float[Array, " K"] | Float[Array, "N K"],
    log_trans: Float[Array, "K K"] | Float[Array, "N T-1 K K"],
    log_lik: Float[Array, "N T K"],
    lengths: Int[Array, " N"] | None = None,
    mask: Bool[Array, "N T"] | None = None,
    unroll: int = UNROLL,
) -> FilterResult:
    """Unchecked batched forward filter (see :func:`~.hmm.filter_batch`); jit-friendly fast path."""
    core = partial(_filter_core, unroll=unroll)
    args = (_broadcast_pi0(log_pi0, log_lik), log_trans, log_lik, lengths, mask)
    return _in_chunks(core, log_trans.ndim == 4, *args)


def _filter_core(log_pi0, log_trans, log_lik, lengths, mask, unroll):
    valid, ll = _prepare_tm(log_lik, mask, lengths)
    B = _step_matrices(log_trans, ll, valid)
    la, mu = _log_forward(log_pi0.T, B, ll, unroll)
    return FilterResult(*_filter_outputs(la, mu, valid, lengths)[:2])


def smoother_batch_kernel(
    log_pi0: Float[Array, " K"] | Float[Array, "N K"],
    log_trans: Float[Array, "K K"] | Float[Array, "N T-1 K K"],
    log_lik: Float[Array, "N T K"],
    lengths: Int[Array, " N"] | None = None,
    mask: Bool[Array, "N T"] | None = None,
    sum_pairwise: bool = False,
    unroll: int = UNROLL,
) -> Posterior:
    """Unchecked batched smoother (see :func:`~.hmm.smoother_batch`); the E-step's jit-friendly
    path."""
    core = partial(_smoother_core, sum_pairwise=sum_pairwise, unroll=unroll)
    big = log_trans.ndim == 4 or not sum_pairwise  # an (N, T-1, K, K) array is formed
    args = (_broadcast_pi0(log_pi0, log_lik), log_trans, log_lik, lengths, mask)
    return _in_chunks(core, big, *args)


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


def filter_kernel(
    log_pi0: Float[Array, " K"],
    log_trans: Float[Array, "K K"] | Float[Array, "T-1 K K"],
    log_lik: Float[Array, "T K"],
    mask: Bool[Array, " T"] | None = None,
    length: Int[Array, ""] | int | None = None,
    unroll: int = UNROLL,
) -> FilterResult:
    """Unchecked forward filter for one sequence (see :func:`~.hmm.forward_filter`)."""
    return _one(filter_batch_kernel, log_pi0, log_trans, log_lik, mask, length, unroll=unroll)


def smoother_kernel(
    log_pi0: Float[Array, " K"],
    log_trans: Float[Array, "K K"] | Float[Array, "T-1 K K"],
    log_lik: Float[Array, "T K"],
    mask: Bool[Array, " T"] | None = None,
    length: Int[Array, ""] | int | None = None,
    sum_pairwise: bool = False,
    unroll: int = UNROLL,
) -> Posterior:
    """Unchecked forward-backward smoother for one sequence (see :func:`~.hmm.smoother`)."""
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


def _backward_kernel(log_trans, log_lik, mask, length):
    """Unchecked normalised ``log beta (T, K)`` for one sequence (see
    :func:`~.hmm.backward_messages`)."""
    valid, ll = _prepare_tm(
        log_lik[None],
        None if mask is None else mask[None],
        None if length is None else length[None],
    )
    B = _step_matrices(log_trans if log_trans.ndim == 2 else log_trans[None], ll, valid)
    lb = _log_backward(B, ll, valid, UNROLL)[..., 0]
    return lb - _lse(lb, -1)[:, None]
