"""hybrid-ppl: recurrent auto-regressive HMMs for hybrid dynamics and control, in NumPyro.

Numerics are float64. JAX defaults to float32, so the high-level API (``spec.fit``) calls
:func:`enable_x64` for you; call it yourself first thing in a notebook if you build JAX arrays
before touching the library.
"""

import jax


def enable_x64() -> None:
    """Switch JAX to float64 (idempotent). The library assumes it throughout."""
    jax.config.update("jax_enable_x64", True)


from hybrid_ppl import components, envs, inference  # noqa: E402,F401  (envs registers gym ids)
from hybrid_ppl.components import (  # noqa: E402
    AutoRegressive,
    GaussianRegression,
    InitialState,
    LinearFeedback,
    Recurrent,
    Stationary,
)
from hybrid_ppl.fit import FitResult, fit_em, fit_em_many, fit_map  # noqa: E402
from hybrid_ppl.model import ARHMM, RARHMM  # noqa: E402

transitions = components.transitions
dynamics = components.dynamics
controls = components.controls

__version__ = "0.1.0"
__all__ = [
    "ARHMM", "AutoRegressive", "FitResult", "GaussianRegression", "InitialState",
    "LinearFeedback", "RARHMM", "Recurrent", "Stationary", "components", "controls", "dynamics",
    "enable_x64", "envs", "fit_em", "fit_em_many", "fit_map", "inference", "transitions",
]
