"""Parallel-in-time filter and smoother (``lax.associative_scan``), time-varying transitions.

Same arguments and outputs as the sequential functions in :mod:`.hmm`; O(log T) depth instead
of O(T), at O(K^3) instead of O(K^2) work per step, so it pays off on accelerators rather than on
a CPU (see benchmarks/README.md).

Algorithm. Step ``t`` is the log-matrix ``E_t[i, j] = log_trans[t-1, i, j] + log_lik[t, j]``
(``E_0[i, j] = log_pi0[j] + log_lik[0, j]`` for every row ``i``), and chaining steps is the
log-semiring product ``(E ⊗ F)[i, k] = logsumexp_j (E[i, j] + F[j, k])``, which is associative.
The prefix products ``E_0 ⊗ ... ⊗ E_t`` have identical rows, ``log p(y_{0:t}, z_t)``, giving
the filter and the log marginal. The suffix products ``F_t ⊗ ... ⊗ F_{T-2}`` of
``F_t[i, j] = log_trans[t, i, j] + log_lik[t+1, j]`` (a reversed scan) give the backward messages
``log beta_t[i] = logsumexp_k (...)[i, k]``. Smoothed and pairwise marginals then follow
vectorised, exactly as in the sequential smoother. Each element is kept as a max-normalised
log-matrix plus a scalar offset, so neither the matrices nor the normalised outputs lose
precision on long sequences; the log-semiring product is an exact ``logsumexp`` over the inner
index (no probability-space underflow even with log-likelihoods of -1e4 per step).

Padding (``length``) and missing observations (``mask``) behave exactly as in :mod:`.hmm`
(:mod:`.batching`: no likelihood at padded / missing steps, neutral padded transitions); the batch
versions vmap the one-sequence kernels.
"""

# jaxtyping shape strings are not forward references (jaxtyping FAQ)
# ruff: noqa: F722

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
from jax import lax
from jaxtyping import ArrayLike, Bool, Float, Int

from .batching import _mask_steps, _prepare_sequence, _vmap_sequences
from .forward_backward import FilterResult, Posterior
from .logspace import _log_matmul, _lse, _normalise, _shift
from .validation import check_batch, check_sequence


def _combine(x, y):
    """``(L, o)`` elements (max-normalised log-matrix, offset); ``x`` precedes ``y`` in time."""
    (La, oa), (Lb, ob) = x, y
    L = _log_matmul(La, Lb)
    s = _shift(L, axis=(-2, -1))
    return L - s, oa + ob + s[..., 0, 0]


def _elements(E):
    """``E (T, K, K)`` -> max-normalised elements ``(L (T, K, K), offset (T,))``."""
    s = _shift(E, axis=(-2, -1))
    return E - s, s[:, 0, 0]


def _parallel_forward(log_pi0, log_trans, ll, valid, length):
    """Returns ``log_marginal ()`` and normalised ``log_alpha (T, K)`` (all steps)."""
    T, K = ll.shape
    E0 = jnp.broadcast_to(log_pi0 + ll[0], (1, K, K))
    E = jnp.concatenate([E0, log_trans + ll[1:, None, :]])
    L, o = lax.associative_scan(_combine, _elements(E))
    rows = L[:, 0, :]  # (T, K), prefix rows are all equal
    norm = _lse(rows)
    last = T - 1 if length is None else length - 1
    log_marginal = norm[last] + o[last]
    return log_marginal, rows - norm[:, None]


def _parallel_backward(log_trans, ll):
    """Normalised ``log_beta (T, K)`` (``logsumexp = 0`` per step, ``-log K`` at the end)."""
    T, K = ll.shape
    end = jnp.full((1, K), -jnp.log(K), ll.dtype)
    if T == 1:
        return end
    F = log_trans + ll[1:, None, :]  # (T-1, K, K)
    L, _ = lax.associative_scan(lambda a, b: _combine(b, a), _elements(F), reverse=True)
    lb = _lse(L, axis=-1)  # (T-1, K)
    lb = lb - _lse(lb)[:, None]
    return jnp.concatenate([lb, end])


def parallel_filter_kernel(log_pi0, log_trans, log_lik, mask=None, length=None):
    """Unchecked parallel filter for one sequence (see :func:`parallel_forward_filter`)."""
    valid, ll, log_trans = _prepare_sequence(log_trans, log_lik, mask, length)
    log_marginal, log_alpha = _parallel_forward(log_pi0, log_trans, ll, valid, length)
    return FilterResult(log_marginal, _mask_steps(log_alpha, valid, -jnp.inf))


def parallel_smoother_kernel(
    log_pi0, log_trans, log_lik, mask=None, length=None, sum_pairwise=False
):
    """Unchecked parallel smoother for one sequence (see :func:`parallel_smoother`)."""
    valid, ll, log_trans = _prepare_sequence(log_trans, log_lik, mask, length)
    log_marginal, log_alpha = _parallel_forward(log_pi0, log_trans, ll, valid, length)
    log_beta = _parallel_backward(log_trans, ll)
    ls = log_alpha + log_beta
    smoothed = _mask_steps(jnp.exp(ls - _lse(ls)[:, None]), valid, 0.0)
    lp = log_alpha[:-1, :, None] + log_trans + (ll + log_beta)[1:, None, :]
    m = _shift(lp, axis=(-2, -1))
    pw = jnp.where(valid[1:, None, None], _normalise(jnp.exp(lp - m), (-2, -1)), 0.0)
    if sum_pairwise:
        pw = jnp.sum(pw, axis=0)
    log_filtered = _mask_steps(log_alpha, valid, -jnp.inf)
    return Posterior(log_marginal, log_filtered, smoothed, pw)


# =========================================================================== public API


@jax.jit
def _pfilter_jit(log_pi0, log_trans, log_lik, mask, length):
    return parallel_filter_kernel(log_pi0, log_trans, log_lik, mask, length)


@partial(jax.jit, static_argnames=("sum_pairwise",))
def _psmoother_jit(log_pi0, log_trans, log_lik, mask, length, sum_pairwise):
    return parallel_smoother_kernel(log_pi0, log_trans, log_lik, mask, length, sum_pairwise)


def parallel_forward_filter(
    log_pi0: Float[ArrayLike, " K"],
    log_trans: Float[ArrayLike, "K K"] | Float[ArrayLike, "T-1 K K"],
    log_lik: Float[ArrayLike, "T K"],
    mask: Bool[ArrayLike, " T"] | None = None,
    length: Int[ArrayLike, ""] | None = None,
) -> FilterResult:
    """Parallel-in-time :func:`~hybrid_ppl.inference.forward_filter` (same arguments/outputs)."""
    return _pfilter_jit(*check_sequence(log_pi0, log_trans, log_lik, mask, length))


def parallel_smoother(
    log_pi0: Float[ArrayLike, " K"],
    log_trans: Float[ArrayLike, "K K"] | Float[ArrayLike, "T-1 K K"],
    log_lik: Float[ArrayLike, "T K"],
    mask: Bool[ArrayLike, " T"] | None = None,
    length: Int[ArrayLike, ""] | None = None,
    *,
    sum_pairwise: bool = False,
) -> Posterior:
    """Parallel-in-time :func:`~hybrid_ppl.inference.smoother` (same arguments/outputs)."""
    args = check_sequence(log_pi0, log_trans, log_lik, mask, length)
    return _psmoother_jit(*args, sum_pairwise=sum_pairwise)


@jax.jit
def _pfilter_batch_jit(log_pi0, log_trans, log_lik, lengths, mask):
    return _vmap_sequences(parallel_filter_kernel, log_pi0, log_trans, log_lik, lengths, mask)


@partial(jax.jit, static_argnames=("sum_pairwise",))
def _psmoother_batch_jit(log_pi0, log_trans, log_lik, lengths, mask, sum_pairwise):
    args = (log_pi0, log_trans, log_lik, lengths, mask)
    return _vmap_sequences(parallel_smoother_kernel, *args, sum_pairwise=sum_pairwise)


def parallel_filter_batch(
    log_pi0: Float[ArrayLike, " K"] | Float[ArrayLike, "N K"],
    log_trans: Float[ArrayLike, "K K"] | Float[ArrayLike, "N T-1 K K"],
    log_lik: Float[ArrayLike, "N T K"],
    lengths: Int[ArrayLike, " N"] | None = None,
    mask: Bool[ArrayLike, "N T"] | None = None,
) -> FilterResult:
    """Parallel-in-time :func:`~hybrid_ppl.inference.filter_batch` (same arguments/outputs)."""
    return _pfilter_batch_jit(*check_batch(log_pi0, log_trans, log_lik, lengths, mask))


def parallel_smoother_batch(
    log_pi0: Float[ArrayLike, " K"] | Float[ArrayLike, "N K"],
    log_trans: Float[ArrayLike, "K K"] | Float[ArrayLike, "N T-1 K K"],
    log_lik: Float[ArrayLike, "N T K"],
    lengths: Int[ArrayLike, " N"] | None = None,
    mask: Bool[ArrayLike, "N T"] | None = None,
    *,
    sum_pairwise: bool = False,
) -> Posterior:
    """Parallel-in-time :func:`~hybrid_ppl.inference.smoother_batch` (same arguments/outputs)."""
    args = check_batch(log_pi0, log_trans, log_lik, lengths, mask)
    return _psmoother_batch_jit(*args, sum_pairwise=sum_pairwise)
