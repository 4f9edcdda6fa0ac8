"""The checked, jit-compiled public entry points of the sequential inference core.

Each function validates its arguments (:mod:`.validation`: shapes always, values when concrete)
and runs one jitted kernel: the log-space forward-backward of :mod:`.forward_backward` (exact for
any contrast; its docstring gives the argument) or the Viterbi / sampling kernels of
:mod:`.paths`. Single sequences take ``mask (T,)`` and ``length``; batches a padded ``(N, T, K)``
array with ``lengths (N,)`` and ``mask (N, T)`` (:mod:`.batching`). The shape annotations are
documentation only (jaxtyping, not checked at runtime).
"""

# jaxtyping shape strings are not forward references (jaxtyping FAQ)
# ruff: noqa: F722

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Bool, Float, Int, PRNGKeyArray

from .batching import _broadcast_pi0, _vmap_sequences
from .forward_backward import (
    FilterResult,
    Posterior,
    _backward_kernel,
    filter_batch_kernel,
    filter_kernel,
    smoother_batch_kernel,
    smoother_kernel,
)
from .paths import sample_kernel, viterbi_kernel
from .validation import check_batch, check_sequence

# --------------------------------------------------------------------------- one sequence


@partial(jax.jit, static_argnames=("sum_pairwise",))
def _smoother_jit(log_pi0, log_trans, log_lik, mask, length, sum_pairwise):
    return smoother_kernel(log_pi0, log_trans, log_lik, mask, length, sum_pairwise)


@jax.jit
def _filter_jit(log_pi0, log_trans, log_lik, mask, length):
    return filter_kernel(log_pi0, log_trans, log_lik, mask, length)


_backward_jit = jax.jit(_backward_kernel)
_viterbi_jit = jax.jit(viterbi_kernel)
_sample_jit = jax.jit(sample_kernel, static_argnames=("num_samples",))


def forward_filter(
    log_pi0: Float[ArrayLike, " K"],
    log_trans: Float[ArrayLike, "K K"] | Float[ArrayLike, "T-1 K K"],
    log_lik: Float[ArrayLike, "T K"],
    mask: Bool[ArrayLike, " T"] | None = None,
    length: Int[ArrayLike, ""] | None = None,
) -> FilterResult:
    """Forward filter (log space, exact for any contrast; see :mod:`.forward_backward`).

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
    log_pi0: Float[ArrayLike, " K"],
    log_trans: Float[ArrayLike, "K K"] | Float[ArrayLike, "T-1 K K"],
    log_lik: Float[ArrayLike, "T K"],
    mask: Bool[ArrayLike, " T"] | None = None,
    length: Int[ArrayLike, ""] | None = None,
    *,
    sum_pairwise: bool = False,
) -> Posterior:
    """Forward-backward smoother with pairwise marginals (arguments as :func:`forward_filter`).

    Returns ``Posterior(log_marginal (), log_filtered (T, K), smoothed (T, K),
    pairwise (T-1, K, K))``; with ``sum_pairwise=True`` the pairwise field is the sum over t,
    ``(K, K)`` (expected transition counts for a stationary M-step; cheaper for a stationary
    ``log_trans`` since no ``(T-1, K, K)`` array is formed).
    """
    args = check_sequence(log_pi0, log_trans, log_lik, mask, length)
    return _smoother_jit(*args, sum_pairwise=sum_pairwise)


def backward_messages(
    log_trans: Float[ArrayLike, "K K"] | Float[ArrayLike, "T-1 K K"],
    log_lik: Float[ArrayLike, "T K"],
    mask: Bool[ArrayLike, " T"] | None = None,
    length: Int[ArrayLike, ""] | None = None,
) -> Float[Array, "T K"]:
    """Normalised backward messages ``log beta (T, K)``.

    ``beta_t(k) ∝ p(y_{t+1:T-1} | z_t = k)``, normalised so that ``logsumexp(log_beta[t]) = 0``
    (``log beta_{T-1}`` and every padded step are ``-log K``).
    """
    K = jnp.shape(log_lik)[-1]
    lp0 = jnp.full((K,), -jnp.log(K)) if K else jnp.zeros((0,))
    _, log_trans, log_lik, mask, length = check_sequence(lp0, log_trans, log_lik, mask, length)
    return _backward_jit(log_trans, log_lik, mask, length)


def viterbi(
    log_pi0: Float[ArrayLike, " K"],
    log_trans: Float[ArrayLike, "K K"] | Float[ArrayLike, "T-1 K K"],
    log_lik: Float[ArrayLike, "T K"],
    mask: Bool[ArrayLike, " T"] | None = None,
    length: Int[ArrayLike, ""] | None = None,
) -> Int[Array, " T"]:
    """Most likely state path ``argmax_z p(z | y)``, ``(T,)`` int32 (``-1`` at padded steps).

    Max-plus recursion in log space; ties go to the lowest state index.
    """
    args = check_sequence(log_pi0, log_trans, log_lik, mask, length)
    return _viterbi_jit(*args)


def sample_posterior(
    key: PRNGKeyArray,
    log_pi0: Float[ArrayLike, " K"],
    log_trans: Float[ArrayLike, "K K"] | Float[ArrayLike, "T-1 K K"],
    log_lik: Float[ArrayLike, "T K"],
    mask: Bool[ArrayLike, " T"] | None = None,
    length: Int[ArrayLike, ""] | None = None,
    num_samples: int | None = None,
) -> Int[Array, " T"] | Int[Array, "num_samples T"]:
    """Posterior state paths by forward-filter-backward-sample.

    Draws ``z_{T-1} ~ p(z_{T-1} | y)`` then ``z_t ~ p(z_t | z_{t+1}, y_{0:t}) ∝ alpha_t[i]
    A_t[i, z_{t+1}]``. Returns ``(T,)`` int32, or ``(num_samples, T)``; ``-1`` at padded steps.
    """
    args = check_sequence(log_pi0, log_trans, log_lik, mask, length)
    if num_samples is not None and (int(num_samples) != num_samples or num_samples < 1):
        raise ValueError(f"num_samples: expected a positive int or None; got {num_samples!r}")
    return _sample_jit(key, *args, num_samples=num_samples)


# --------------------------------------------------------------------------- padded batches


@partial(jax.jit, static_argnames=("sum_pairwise",))
def _smoother_batch_jit(log_pi0, log_trans, log_lik, lengths, mask, sum_pairwise):
    lp = _broadcast_pi0(log_pi0, log_lik)
    return smoother_batch_kernel(lp, log_trans, log_lik, lengths, mask, sum_pairwise)


@jax.jit
def _filter_batch_jit(log_pi0, log_trans, log_lik, lengths, mask):
    return filter_batch_kernel(_broadcast_pi0(log_pi0, log_lik), log_trans, log_lik, lengths, mask)


@jax.jit
def _viterbi_batch_jit(log_pi0, log_trans, log_lik, lengths, mask):
    return _vmap_sequences(viterbi_kernel, log_pi0, log_trans, log_lik, lengths, mask)


def smoother_batch(
    log_pi0: Float[ArrayLike, " K"] | Float[ArrayLike, "N K"],
    log_trans: Float[ArrayLike, "K K"] | Float[ArrayLike, "N T-1 K K"],
    log_lik: Float[ArrayLike, "N T K"],
    lengths: Int[ArrayLike, " N"] | None = None,
    mask: Bool[ArrayLike, "N T"] | None = None,
    *,
    sum_pairwise: bool = False,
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


def filter_batch(
    log_pi0: Float[ArrayLike, " K"] | Float[ArrayLike, "N K"],
    log_trans: Float[ArrayLike, "K K"] | Float[ArrayLike, "N T-1 K K"],
    log_lik: Float[ArrayLike, "N T K"],
    lengths: Int[ArrayLike, " N"] | None = None,
    mask: Bool[ArrayLike, "N T"] | None = None,
) -> FilterResult:
    """Forward filter over a padded batch (arguments as :func:`smoother_batch`).

    Returns ``FilterResult(log_marginal (N,), log_filtered (N, T, K))``.
    """
    args = check_batch(log_pi0, log_trans, log_lik, lengths, mask)
    return _filter_batch_jit(*args)


def viterbi_batch(
    log_pi0: Float[ArrayLike, " K"] | Float[ArrayLike, "N K"],
    log_trans: Float[ArrayLike, "K K"] | Float[ArrayLike, "N T-1 K K"],
    log_lik: Float[ArrayLike, "N T K"],
    lengths: Int[ArrayLike, " N"] | None = None,
    mask: Bool[ArrayLike, "N T"] | None = None,
) -> Int[Array, "N T"]:
    """Viterbi paths over a padded batch, ``(N, T)`` int32, ``-1`` at padded steps."""
    args = check_batch(log_pi0, log_trans, log_lik, lengths, mask)
    return _viterbi_batch_jit(*args)
