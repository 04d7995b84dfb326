r"""prefopt: learning what a person prefers from pairwise preferences and coactive
suggestions, and deciding what to ask next.

prefopt models preferences (Laplace preference GPs, Bayesian linear utilities)
as BoTorch models, proposes queries (CoSpar, LineCoSpar, Dueling Posterior
Sampling, EUBO), simulates people, runs batched simulated studies, and evaluates
exoskeleton gaits with Pinocchio. It does not run robot controllers.
"""

from __future__ import annotations

from prefopt.data import ComparisonKind, PreferenceData
from prefopt.exceptions import (
    InputDataError,
    InputDataWarning,
    ModelFittingError,
    NumericsWarning,
    PrefoptError,
    PrefoptWarning,
    UnsupportedError,
)

__version__ = "0.1.0"

__all__ = [
    "ComparisonKind",
    "InputDataError",
    "InputDataWarning",
    "ModelFittingError",
    "NumericsWarning",
    "PreferenceData",
    "PrefoptError",
    "PrefoptWarning",
    "UnsupportedError",
    "__version__",
]
