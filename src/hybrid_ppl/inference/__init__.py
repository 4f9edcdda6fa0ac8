"""Message passing over a discrete chain with time-varying transitions (pure JAX).

Sequential (``lax.scan``) and parallel-in-time (``lax.associative_scan``) filters and smoothers,
Viterbi, posterior sampling, a one-step online update, and padded ragged batches. Everything
jits, vmaps and differentiates. Knows nothing about NumPyro, dynamics or controls.
"""

from .hmm import (
    FilterResult,
    Posterior,
    backward_messages,
    filter_batch,
    filter_batch_kernel,
    filter_kernel,
    filter_start,
    filter_step,
    forward_filter,
    sample_posterior,
    smoother,
    smoother_batch,
    smoother_batch_kernel,
    smoother_kernel,
    viterbi,
    viterbi_batch,
)
from .parallel import (
    parallel_filter_batch,
    parallel_forward_filter,
    parallel_smoother,
    parallel_smoother_batch,
)

__all__ = [
    "FilterResult",
    "Posterior",
    "backward_messages",
    "filter_batch",
    "filter_batch_kernel",
    "filter_kernel",
    "filter_start",
    "filter_step",
    "forward_filter",
    "parallel_filter_batch",
    "parallel_forward_filter",
    "parallel_smoother",
    "parallel_smoother_batch",
    "sample_posterior",
    "smoother",
    "smoother_batch",
    "smoother_batch_kernel",
    "smoother_kernel",
    "viterbi",
    "viterbi_batch",
]
