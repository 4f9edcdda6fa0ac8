"""Model components: each owns its NumPyro sites, its per-state log likelihood and its M-step.

The contract each role follows is written down in :mod:`hybrid_ppl.components.base`.
"""

from .base import (
    ControlsComponent,
    DynamicsComponent,
    InitialStateComponent,
    TransitionsComponent,
    TransitionStats,
)
from .controls import LinearFeedback
from .dynamics import AutoRegressive, PolynomialAutoRegressive
from .initial import InitialState
from .regression import GaussianRegression, PooledFit
from .source_recurrent import SourceRecurrent
from .student_t import StudentTAutoRegressive
from .transitions import Linear, Neural, Polynomial, Recurrent, Stationary, Sticky

__all__ = [
    "AutoRegressive", "ControlsComponent", "DynamicsComponent", "GaussianRegression",
    "InitialState", "InitialStateComponent", "Linear", "LinearFeedback", "Neural", "Polynomial",
    "PolynomialAutoRegressive", "PooledFit", "Recurrent", "SourceRecurrent", "Stationary",
    "Sticky", "StudentTAutoRegressive", "TransitionStats", "TransitionsComponent",
]
