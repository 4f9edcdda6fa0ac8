"""hybrid-ppl: recurrent auto-regressive HMMs for hybrid dynamics and control, in NumPyro.

Numerics are float64. JAX defaults to float32 and the library does not change global settings
behind your back: call :func:`enable_x64` first thing (every public entry point raises a
``RuntimeError`` saying so otherwise). :func:`enable_compilation_cache` opts in to JAX's
persistent compilation cache.
"""

from hybrid_ppl.config import enable_compilation_cache, enable_x64, require_x64  # noqa: I001
from hybrid_ppl import components, envs, inference  # noqa: E402,F401
from hybrid_ppl.components import (  # noqa: E402
    AutoRegressive,
    GaussianRegression,
    InitialState,
    LinearFeedback,
    PolynomialAutoRegressive,
    Recurrent,
    SourceRecurrent,
    Stationary,
    StudentTAutoRegressive,
)
from hybrid_ppl.fit import (  # noqa: E402
    Ensemble, FitResult, fit_em, fit_em_many, fit_ensemble, fit_map, fit_nuts)
from hybrid_ppl.fit.mcmc import SamplerWarning  # noqa: E402
from hybrid_ppl.fit.relabel import permute_params, relabel_draws, relabel_posterior  # noqa: E402
from hybrid_ppl.control import HybridController  # noqa: E402
from hybrid_ppl.model import ARHMM, RARHMM  # noqa: E402
from hybrid_ppl import predictive  # noqa: E402
from hybrid_ppl.predictive import coverage, forecast_bands, forecast_draws  # noqa: E402
from hybrid_ppl import selection  # noqa: E402
from hybrid_ppl.selection import Comparison, compare_models, plot_comparison  # noqa: E402

transitions = components.transitions
dynamics = components.dynamics
controls = components.controls

__version__ = "0.1.0"
__all__ = [
    "ARHMM", "AutoRegressive", "Comparison", "Ensemble", "FitResult", "GaussianRegression",
    "HybridController", "InitialState",
    "LinearFeedback", "PolynomialAutoRegressive", "RARHMM", "Recurrent", "SamplerWarning",
    "SourceRecurrent", "Stationary",
    "StudentTAutoRegressive", "compare_models",
    "components", "controls", "coverage", "dynamics",
    "enable_compilation_cache", "enable_x64", "envs", "fit_em", "fit_em_many", "fit_ensemble",
    "fit_map",
    "fit_nuts", "forecast_bands", "forecast_draws", "inference", "permute_params",
    "plot_comparison", "predictive", "relabel_draws",
    "relabel_posterior", "require_x64", "selection", "transitions",
]
