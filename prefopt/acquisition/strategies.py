r"""The query strategies of :mod:`prefopt.acquisition` behind the loop's protocol.

Each class wraps one strategy for :func:`~prefopt.experiments.loop.run_preference_loop`
(see :mod:`prefopt.acquisition.protocol`), on a grid (a fixed candidate set)
and, where it makes sense, in a box:

=================  =================================  ==========================================
name               grid                               box
=================  =================================  ==========================================
``cospar``         :class:`CoSpar` (``n``, ``b``)     (use ``linecospar``)
``linecospar``     (use ``cospar``)                   :class:`LineCoSpar` (``n``, ``b``)
``dps``            :class:`DuelingPosteriorSampling`  DPS on visited ∪ uniform points
``eubo``           :class:`DiscreteEUBO`              EUBO on visited ∪ uniform points
``qeubo``          (box only)                         :class:`ContinuousQEUBO`, per run
``random``         :class:`RandomQuery`               two uniform points of the box
=================  =================================  ==========================================

DPS, EUBO, qEUBO and random pairs execute two new actions per iteration and ask
one question about them; CoSpar and LineCoSpar follow their ``n, b`` schedule.
"""

from __future__ import annotations

from prefopt import random as prandom
from prefopt.acquisition.base import Query
from prefopt.acquisition.baselines import ContinuousQEUBO, DiscreteEUBO, RandomQuery, pair_query
from prefopt.acquisition.candidates import snap_to_grid
from prefopt.acquisition.linecospar import LineCoSpar
from prefopt.acquisition.posterior_sampling import CoSpar, DuelingPosteriorSampling
from prefopt.acquisition.protocol import QueryContext, Strategy, box_candidates
from prefopt.exceptions import InputDataError
from prefopt.models.candidates import CandidatePrior

__all__ = [
    "STRATEGY_NAMES",
    "CoSparStrategy",
    "DPSStrategy",
    "EUBOStrategy",
    "LineCoSparStrategy",
    "QEUBOStrategy",
    "RandomStrategy",
    "make_strategy",
]


def _cached_prior(context: QueryContext) -> CandidatePrior | None:
    cache = context.cache
    return None if cache is None else cache.prior


class CoSparStrategy(Strategy):
    """CoSpar on a grid: ``n`` joint posterior samples, their argmaxes, ``b`` buffered actions."""

    name = "cospar"
    domains = ("grid",)

    def __init__(self, num_samples: int = 1, buffer_size: int = 1) -> None:
        """Create the strategy (``n = num_samples``, ``b = buffer_size``; see :class:`CoSpar`)."""
        CoSpar.check_schedule(num_samples, buffer_size)
        self.num_new, self.buffer_size = num_samples, buffer_size

    def propose(self, context: QueryContext) -> Query:
        """CoSpar's query on the grid, reusing the loop's cached prior factor."""
        strategy = CoSpar(
            context.model, self.num_new, self.buffer_size, prior=_cached_prior(context)
        )
        return strategy(context.candidates, buffer=context.buffer, generator=context.generator)


class LineCoSparStrategy(Strategy):
    """LineCoSpar in a box: CoSpar on the visited actions and a random line."""

    name = "linecospar"
    domains = ("box",)

    def __init__(
        self,
        num_samples: int = 1,
        buffer_size: int = 1,
        *,
        coordinate_aligned: bool = False,
        snap: bool | None = None,
        max_redraws: int = 0,
    ) -> None:
        """Create the strategy.

        Args:
            num_samples, buffer_size: ``n`` and ``b``.
            coordinate_aligned, max_redraws: As :class:`LineCoSpar`.
            snap: Round line points to the step grid (default: as the box does).
        """
        CoSpar.check_schedule(num_samples, buffer_size)
        self.num_new, self.buffer_size = num_samples, buffer_size
        self.coordinate_aligned, self.snap, self.max_redraws = (
            coordinate_aligned,
            snap,
            max_redraws,
        )

    def propose(self, context: QueryContext) -> Query:
        """LineCoSpar's query (a :class:`LineQuery` with the incumbent)."""
        assert context.bounds is not None and context.step is not None
        strategy = LineCoSpar(
            context.model,
            context.bounds,
            context.step,
            self.num_new,
            self.buffer_size,
            coordinate_aligned=self.coordinate_aligned,
            snap=context.snap if self.snap is None else self.snap,
            max_redraws=self.max_redraws,
        )
        return strategy(
            context.candidates,
            buffer=context.buffer,
            visited_mask=context.candidate_mask,
            generator=context.generator,
        )


class DPSStrategy(Strategy):
    """Dueling Posterior Sampling: two posterior draws, their argmaxes, one duel."""

    name = "dps"

    def __init__(self, num_random: int = 64) -> None:
        """Create the strategy (``num_random``: uniform box points added to the visited ones)."""
        self.num_new, self.buffer_size, self.num_random = 2, 0, num_random

    def propose(self, context: QueryContext) -> Query:
        """Two joint draws on the grid (or on visited ∪ uniform points of the box)."""
        if context.bounds is None:
            dps = DuelingPosteriorSampling(context.model, prior=_cached_prior(context))
            return dps(context.candidates, generator=context.generator)
        cand, mask = box_candidates(context, self.num_random)
        dps = DuelingPosteriorSampling(context.model)
        return dps(cand, generator=context.generator, candidate_mask=mask)


class EUBOStrategy(Strategy):
    """The pair of largest analytic EUBO among the candidates (all pairs, chunked)."""

    name = "eubo"

    def __init__(self, num_random: int = 64, chunk_size: int = 65536) -> None:
        """Create the strategy (``num_random`` uniform points in a box; EUBO chunk size)."""
        self.num_new, self.buffer_size = 2, 0
        self.num_random, self.chunk_size = num_random, chunk_size

    def propose(self, context: QueryContext) -> Query:
        """EUBO on the grid, or on visited ∪ uniform points of the box."""
        eubo = DiscreteEUBO(context.model, chunk_size=self.chunk_size)
        if context.bounds is None:
            return eubo(context.candidates)
        cand, mask = box_candidates(context, self.num_random)
        query = eubo(cand, candidate_mask=mask)
        return Query(
            points=query.points,
            candidate_indices=None,
            items=query.items,
            pairs=query.pairs,
            pair_mask=query.pair_mask,
        )


class QEUBOStrategy(Strategy):
    """qEUBO maximized over the box with ``optimize_acqf``, one run at a time."""

    name = "qeubo"
    batched = False
    domains = ("box",)

    def __init__(self, num_restarts: int = 4, raw_samples: int = 64, mc_samples: int = 64) -> None:
        """Create the strategy (settings of :class:`ContinuousQEUBO`)."""
        self.num_new, self.buffer_size = 2, 0
        self.options = dict(
            num_restarts=num_restarts, raw_samples=raw_samples, mc_samples=mc_samples
        )

    def propose(self, context: QueryContext) -> Query:
        """The qEUBO-optimal pair of one run (snapped to the step grid if the box snaps)."""
        assert context.bounds is not None
        query = ContinuousQEUBO(context.model, context.bounds, **self.options)(
            generator=context.generator
        )
        if context.snap and context.step is not None:
            return pair_query(snap_to_grid(query.points, context.bounds, context.step), None)
        return query


class RandomStrategy(Strategy):
    """Two distinct uniformly random candidates (grid) or two uniform points (box)."""

    name = "random"

    def __init__(self) -> None:
        """Create the strategy."""
        self.num_new, self.buffer_size = 2, 0

    def propose(self, context: QueryContext) -> Query:
        """The random pair."""
        if context.bounds is None:
            return RandomQuery(context.model)(context.candidates, generator=context.generator)
        lb, ub = context.bounds
        batch, d = context.buffer.shape[:-2], context.bounds.shape[-1]
        points = lb + (ub - lb) * prandom.rand((*batch, 2, d), context.generator)
        if context.snap and context.step is not None:
            points = snap_to_grid(points, context.bounds, context.step)
        return pair_query(points, None)


STRATEGY_NAMES = ("cospar", "linecospar", "dps", "eubo", "qeubo", "random")


def make_strategy(
    name: str,
    domain: str,
    *,
    num_samples: int = 1,
    buffer_size: int = 1,
    coordinate_aligned: bool = False,
    max_redraws: int = 0,
) -> Strategy:
    """The strategy ``name`` for a ``"grid"`` or ``"box"`` domain.

    ``num_samples`` and ``buffer_size`` are CoSpar's and LineCoSpar's ``n, b``
    (the other strategies ask one pair of two new actions); ``coordinate_aligned``
    and ``max_redraws`` are LineCoSpar's.

    Raises:
        InputDataError: On an unknown name.
        UnsupportedError: If the strategy does not run on the domain.
    """
    if name == "cospar" and domain == "box":
        raise InputDataError("in a box, CoSpar runs on lines: use strategy 'linecospar'")
    if name == "linecospar" and domain == "grid":
        raise InputDataError("LineCoSpar explores a box; on a grid use strategy 'cospar'")
    strategy: Strategy
    if name == "cospar":
        strategy = CoSparStrategy(num_samples, buffer_size)
    elif name == "linecospar":
        strategy = LineCoSparStrategy(
            num_samples, buffer_size, coordinate_aligned=coordinate_aligned, max_redraws=max_redraws
        )
    elif name == "dps":
        strategy = DPSStrategy()
    elif name == "eubo":
        strategy = EUBOStrategy()
    elif name == "qeubo":
        strategy = QEUBOStrategy()
    elif name == "random":
        strategy = RandomStrategy()
    else:
        raise InputDataError(f"unknown strategy {name!r}; expected one of {list(STRATEGY_NAMES)}")
    strategy.check_domain(domain)
    return strategy
