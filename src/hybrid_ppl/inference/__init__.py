"""Message passing over a discrete chain with time-varying transitions (pure JAX).

Sequential (``lax.scan``) and parallel-in-time (``lax.associative_scan``) filters and smoothers,
Viterbi, posterior sampling, a one-step online update, and padded ragged batches. Everything
jits, vmaps and differentiates. Knows nothing about NumPyro, dynamics or controls.

Modules: :mod:`.hmm` (checked, jitted public functions), :mod:`.forward_backward` (the log-space
forward-backward kernels and why they are exact), :mod:`.paths` (Viterbi, posterior sampling),
:mod:`.online` (one-step filter update), :mod:`.parallel` (associative-scan versions),
:mod:`.batching` (padding, masks, chunks of sequences), :mod:`.logspace` (``logsumexp`` and
shifts), :mod:`.validation` (argument checks).
"""

from .forward_backward import (
    FilterResult,
    Posterior,
    filter_batch_kernel,
    filter_kernel,
    smoother_batch_kernel,
    smoother_kernel,
)
from .hmm import (
    backward_messages,
    filter_batch,
    forward_filter,
    sample_posterior,
    smoother,
    smoother_batch,
    viterbi,
    viterbi_batch,
)
from .online import filter_start, filter_step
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
