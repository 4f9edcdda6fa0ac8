"""Model components: each owns its NumPyro sites, its per-state log likelihood and its M-step."""

from .controls import LinearFeedback
from .dynamics import AutoRegressive
from .initial import InitialState
from .regression import GaussianRegression
from .transitions import Linear, Neural, Polynomial, Recurrent, Stationary, Sticky

__all__ = [
    "AutoRegressive", "GaussianRegression", "InitialState", "Linear", "LinearFeedback", "Neural",
    "Polynomial", "Recurrent", "Stationary", "Sticky",
]
