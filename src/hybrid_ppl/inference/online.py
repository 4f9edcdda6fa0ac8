"""Online filtering, one observation at a time: :func:`filter_start` then :func:`filter_step`.

The same log-space recursion as the forward pass in :mod:`.forward_backward`, on one belief:
``pred[j] = logsumexp_i (log_belief[i] + log_trans_t[i, j])``, then ``u = pred + log_lik_t``,
``log p(y_t | y_{0:t-1}) = logsumexp(u)`` and the new belief ``u - logsumexp(u)``. Every
``logsumexp`` shifts by its max, so the update is exact for any contrast, like the batch filter.
"""

# jaxtyping shape strings are not forward references (jaxtyping FAQ)
# ruff: noqa: F722

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from .logspace import _lse


def filter_step(
    log_belief: Float[ArrayLike, " K"],
    log_trans_t: Float[ArrayLike, "K K"],
    log_lik_t: Float[ArrayLike, " K"],
) -> tuple[Float[Array, ""], Float[Array, " K"]]:
    """One online filter update: predict with the transition, then condition on the likelihood.

    Args:
      log_belief: ``(K,)`` ``log p(z_{t-1} | y_{0:t-1})``.
      log_trans_t: ``(K, K)`` ``log p(z_t = j | z_{t-1} = i)`` (the transition *into* step t).
      log_lik_t: ``(K,)`` ``log p(y_t | z_t)``.

    Returns:
      ``(log_normaliser (), new_log_belief (K,))`` with ``log_normaliser = log p(y_t | y_{0:t-1})``
      and ``new_log_belief = log p(z_t | y_{0:t})``. Start a sequence with :func:`filter_start`;
      repeated :func:`filter_step` after it reproduces :func:`~.hmm.forward_filter`.
    """
    log_belief = jnp.asarray(log_belief)
    K = log_belief.shape[-1] if log_belief.ndim else 0
    _check_step_shapes(log_belief, log_trans_t, log_lik_t, K)
    pred = _lse(log_belief[:, None] + log_trans_t, axis=0)
    return _condition(pred, jnp.asarray(log_lik_t))


def filter_start(
    log_pi0: Float[ArrayLike, " K"], log_lik_0: Float[ArrayLike, " K"]
) -> tuple[Float[Array, ""], Float[Array, " K"]]:
    """First online update (no transition): ``(log p(y_0), log p(z_0 | y_0))``."""
    log_pi0 = jnp.asarray(log_pi0)
    K = log_pi0.shape[-1] if log_pi0.ndim else 0
    _check_step_shapes(log_pi0, None, log_lik_0, K, first="log_pi0")
    return _condition(log_pi0, jnp.asarray(log_lik_0))


def _condition(log_pred, log_lik_t):
    u = log_pred + log_lik_t
    log_norm = _lse(u)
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
