r"""Simulated people and what they value.

- :mod:`~prefopt.simulation.objectives`: benchmark utilities to maximize
  (:class:`Objective`, gridded functions, Hartmann, compass-gait COT,
  BoTorch test functions); :mod:`~prefopt.simulation.polynomials`: the random
  exoskeleton polynomials.
- :mod:`~prefopt.simulation.cospar_2d`: CoSpar's 100 shipped 2-D functions,
  their reference results and a generator of new draws.
- :mod:`~prefopt.simulation.users`: :class:`SimulatedUser`, noisy and
  irrational pairwise answers.
- :mod:`~prefopt.simulation.coactive`: coactive feedback rules.
"""

from __future__ import annotations

from prefopt.simulation.coactive import (
    BoxFeedback,
    CoactiveFeedback,
    CoSparGradientFeedback,
    GradientFeedback,
    RandomStepFeedback,
    gradient_thresholds,
)
from prefopt.simulation.cospar_2d import (
    COSPAR_2D_VARIANTS,
    cospar_2d_grid,
    grid_gradient,
    load_cospar_2d_objectives,
    load_cospar_2d_reference_results,
    sample_cospar_2d_functions,
)
from prefopt.simulation.objectives import (
    COMPASS_GAIT_COT_COEFFICIENTS,
    BoTorchObjective,
    GridObjective,
    Objective,
    compass_gait_cot,
    compass_gait_objective,
    hartmann,
)
from prefopt.simulation.polynomials import (
    EXO_LOWER,
    EXO_STEPS,
    EXO_UPPER,
    SeparablePolynomialObjective,
    sample_exo_polynomials,
)
from prefopt.simulation.users import (
    LINKS,
    CoactiveRule,
    ComparisonResult,
    SimulatedUser,
)

__all__ = [
    "COMPASS_GAIT_COT_COEFFICIENTS",
    "COSPAR_2D_VARIANTS",
    "EXO_LOWER",
    "EXO_STEPS",
    "EXO_UPPER",
    "LINKS",
    "BoTorchObjective",
    "BoxFeedback",
    "CoSparGradientFeedback",
    "CoactiveFeedback",
    "CoactiveRule",
    "ComparisonResult",
    "GradientFeedback",
    "GridObjective",
    "Objective",
    "RandomStepFeedback",
    "SeparablePolynomialObjective",
    "SimulatedUser",
    "compass_gait_cot",
    "compass_gait_objective",
    "cospar_2d_grid",
    "gradient_thresholds",
    "grid_gradient",
    "hartmann",
    "load_cospar_2d_objectives",
    "load_cospar_2d_reference_results",
    "sample_cospar_2d_functions",
    "sample_exo_polynomials",
]
