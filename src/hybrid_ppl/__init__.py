"""hybrid-ppl: recurrent auto-regressive HMMs for hybrid dynamics and control, in NumPyro.

Numerics are float64. JAX defaults to float32, so the high-level API calls
:func:`enable_x64` for you; call it yourself first thing in a notebook if you build arrays
before touching the library.
"""

import jax

from hybrid_ppl import envs  # noqa: F401  (registers gymnasium ids)


def enable_x64() -> None:
    """Switch JAX to float64 (idempotent). The library assumes it throughout."""
    jax.config.update("jax_enable_x64", True)


__version__ = "0.1.0"
__all__ = ["enable_x64", "envs"]
