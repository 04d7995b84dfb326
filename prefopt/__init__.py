r"""prefopt: learning what a person prefers from pairwise preferences and coactive
suggestions, and deciding what to ask next.

prefopt models preferences (Laplace preference GPs, Bayesian linear utilities)
as BoTorch models, proposes queries (CoSpar, LineCoSpar, Dueling Posterior
Sampling, EUBO), simulates people, runs batched simulated studies, and evaluates
exoskeleton gaits with Pinocchio (``prefopt.robots``, the ``robots`` extra). It
does not run robot controllers.

The subpackages: :mod:`prefopt.models`, :mod:`prefopt.acquisition`,
:mod:`prefopt.simulation`, :mod:`prefopt.experiments`, :mod:`prefopt.rl`,
:mod:`prefopt.robots`.
"""

from __future__ import annotations

from prefopt.acquisition import (
    CoSpar,
    DiscreteEUBO,
    DuelingPosteriorSampling,
    LineCoSpar,
    Query,
    QueryContext,
    QueryStrategy,
    RandomQuery,
    Strategy,
    make_strategy,
)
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
from prefopt.models import (
    LaplaceMarginalLogLikelihood,
    LogisticLikelihood,
    PreferenceGP,
    ProbitLikelihood,
    prefopt_kernel,
)
from prefopt.random import RunGenerators
from prefopt.simulation import SimulatedUser

__version__ = "0.1.0"

__all__ = [
    "CoSpar",
    "ComparisonKind",
    "DiscreteEUBO",
    "DuelingPosteriorSampling",
    "InputDataError",
    "InputDataWarning",
    "LaplaceMarginalLogLikelihood",
    "LineCoSpar",
    "LogisticLikelihood",
    "ModelFittingError",
    "NumericsWarning",
    "PreferenceData",
    "PreferenceGP",
    "PrefoptError",
    "PrefoptWarning",
    "ProbitLikelihood",
    "Query",
    "QueryContext",
    "QueryStrategy",
    "RandomQuery",
    "RunGenerators",
    "SimulatedUser",
    "Strategy",
    "UnsupportedError",
    "__version__",
    "make_strategy",
    "prefopt_kernel",
]
