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
- The loop's protocol (:mod:`~prefopt.acquisition.protocol`): a :class:`Strategy`
  receives a :class:`QueryContext` (model, grid or box, buffer, a generator per
  run) and returns a :class:`Query`; :mod:`~prefopt.acquisition.strategies`
  wraps every strategy above (:func:`make_strategy` by name).
- BoTorch generation style (like ``MaxPosteriorSampling``, for any BoTorch
  model): :class:`CoSparSampling`, :class:`DPSSampling`.
"""

from __future__ import annotations

from prefopt.acquisition.base import Query, QueryStrategy
from prefopt.acquisition.baselines import ContinuousQEUBO, DiscreteEUBO, RandomQuery
from prefopt.acquisition.candidates import (
    grid_candidates,
    random_line_candidates,
    snap_to_grid,
)
from prefopt.acquisition.generation import CoSparSampling, DPSSampling
from prefopt.acquisition.linecospar import LineCoSpar, LineQuery
from prefopt.acquisition.posterior_sampling import (
    CoSpar,
    DuelingPosteriorSampling,
    cospar_pairs,
    select_argmax,
)
from prefopt.acquisition.protocol import (
    QueryContext,
    Strategy,
    box_candidates,
    pair_with_buffer,
    stack_queries,
)
from prefopt.acquisition.strategies import (
    STRATEGY_NAMES,
    CoSparStrategy,
    DPSStrategy,
    EUBOStrategy,
    LineCoSparStrategy,
    QEUBOStrategy,
    RandomStrategy,
    make_strategy,
)

__all__ = [
    "STRATEGY_NAMES",
    "CoSpar",
    "CoSparSampling",
    "CoSparStrategy",
    "ContinuousQEUBO",
    "DPSSampling",
    "DPSStrategy",
    "DiscreteEUBO",
    "DuelingPosteriorSampling",
    "EUBOStrategy",
    "LineCoSpar",
    "LineCoSparStrategy",
    "LineQuery",
    "QEUBOStrategy",
    "Query",
    "QueryContext",
    "QueryStrategy",
    "RandomQuery",
    "RandomStrategy",
    "Strategy",
    "box_candidates",
    "cospar_pairs",
    "grid_candidates",
    "make_strategy",
    "pair_with_buffer",
    "random_line_candidates",
    "select_argmax",
    "snap_to_grid",
    "stack_queries",
]
