r"""What to ask next.

Two kinds of objects, following BoTorch's ``acquisition`` (values) versus
``generation`` (points) split:

- Query strategies (:class:`QueryStrategy`) return a :class:`Query` (actions to
  execute and pairs to ask about) from a discrete candidate set by posterior
  sampling: :class:`CoSpar` (with Self-Sparring and "better or worse" presets),
  :class:`DuelingPosteriorSampling`, :class:`LineCoSpar`, and the baselines
  :class:`RandomQuery`, :class:`DiscreteEUBO`, :class:`ContinuousQEUBO`.
- Optimizable criteria stay BoTorch acquisition functions
  (``AnalyticExpectedUtilityOfBestOption``, ``qExpectedUtilityOfBestOption``),
  which run on prefopt's models unchanged.
"""

from __future__ import annotations

from prefopt.acquisition.base import Query, QueryStrategy
from prefopt.acquisition.baselines import ContinuousQEUBO, DiscreteEUBO, RandomQuery
from prefopt.acquisition.candidates import (
    grid_candidates,
    random_line_candidates,
    snap_to_grid,
)
from prefopt.acquisition.linecospar import LineCoSpar, LineQuery
from prefopt.acquisition.posterior_sampling import (
    CoSpar,
    DuelingPosteriorSampling,
    cospar_pairs,
    select_argmax,
)

__all__ = [
    "CoSpar",
    "ContinuousQEUBO",
    "DiscreteEUBO",
    "DuelingPosteriorSampling",
    "LineCoSpar",
    "LineQuery",
    "Query",
    "QueryStrategy",
    "RandomQuery",
    "cospar_pairs",
    "grid_candidates",
    "random_line_candidates",
    "select_argmax",
    "snap_to_grid",
]
