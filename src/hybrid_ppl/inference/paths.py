"""State paths: Viterbi (max-plus) and posterior sampling (forward-filter-backward-sample).

Arguments as in :mod:`.forward_backward` (one sequence; the batch versions vmap these). Viterbi
runs in log space: ``delta_{t+1}[j] = max_i (delta_t[i] + log_trans_t[i, j]) + log_lik_{t+1}[j]``
with back-pointers, ties to the lowest state index; no normalisation is needed since a max-plus
recursion cannot underflow. Sampling runs the exact log-space forward pass, draws ``z_{T-1}`` from
the last filtered distribution, then ``z_t ~ p(z_t | z_{t+1}, y_{0:t}) ∝ exp(la_t[i] +
log_trans_t[i, z_{t+1}])`` backwards (``jax.random.categorical`` works on logits, so nothing is
exponentiated outside a max shift). Padded transitions are neutral (0) and paths are ``-1`` at
padded steps.
"""

# jaxtyping shape strings are not forward references (jaxtyping FAQ)
# ruff: noqa: F722

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import lax
from jaxtyping import Array, Bool, Float, Int, PRNGKeyArray

from .batching import _prepare_sequence
from .forward_backward import UNROLL, _log_forward, _step_matrices


def viterbi_kernel(
    log_pi0: Float[Array, " K"],
    log_trans: Float[Array, "K K"] | Float[Array, "T-1 K K"],
    log_lik: Float[Array, "T K"],
    mask: Bool[Array, " T"] | None = None,
    length: Int[Array, ""] | int | None = None,
) -> Int[Array, " T"]:
    """Unchecked Viterbi for one sequence (see :func:`~.hmm.viterbi`)."""
    valid, ll, log_trans = _prepare_sequence(log_trans, log_lik, mask, length)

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


def sample_kernel(
    key: PRNGKeyArray,
    log_pi0: Float[Array, " K"],
    log_trans: Float[Array, "K K"] | Float[Array, "T-1 K K"],
    log_lik: Float[Array, "T K"],
    mask: Bool[Array, " T"] | None = None,
    length: Int[Array, ""] | int | None = None,
    num_samples: int | None = None,
) -> Int[Array, " T"] | Int[Array, "num_samples T"]:
    """Unchecked forward-filter-backward-sample for one sequence (see
    :func:`~.hmm.sample_posterior`)."""
    valid, ll, log_trans = _prepare_sequence(log_trans, log_lik, mask, length)
    T = log_lik.shape[0]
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
