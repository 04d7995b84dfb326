r"""The preference-learning loop, batched over runs.

``R`` independent runs advance in lockstep as one batched
:class:`~prefopt.models.PreferenceGP` (``batch_shape = R``). Every iteration has
the same number of question and suggestion slots in every run; a slot that gets
no answer (an identical pair, an empty buffer, a skipped or tied answer, no
suggestion) stays in the data with weight 0, so runs of different histories
batch together. The model of iteration ``t + 1`` is warm-started from the mode
of iteration ``t`` (new comparisons start at 0 in the dual variable, i.e. the
current posterior mean).

Two action domains:

- :class:`GridDomain`: a fixed candidate set (CoSpar's grid). The latent utility
  lives on the whole grid, whose prior factor is computed once.
- :class:`BoxDomain`: a box explored by LineCoSpar; the datapoints are each run's
  registry of distinct visited actions, keyed by their coordinates.

Any query strategy runs in either domain through one protocol
(:mod:`prefopt.acquisition.protocol`): each iteration the strategy receives a
:class:`~prefopt.acquisition.protocol.QueryContext` (the batched model, the grid
or the box with each run's visited actions, the buffer of recent actions, one
generator per run) and returns a :class:`~prefopt.acquisition.Query` (the
actions to execute and the pairs to ask about). The default is CoSpar on a grid
and LineCoSpar in a box; ``strategy=`` takes a name of
:mod:`prefopt.acquisition.strategies` or any
:class:`~prefopt.acquisition.protocol.Strategy`. Strategies that cannot batch
(``batched = False``) are called run by run with unbatched models.

The result is a :class:`History` of tensors; :func:`history_frame` turns it into
the tidy table of :mod:`prefopt.experiments.results`, and
:meth:`History.preference_data` gives a run's feedback as the
:class:`~prefopt.data.PreferenceData` a model or a session takes.
"""

from collections.abc import Callable, Sequence

import torch

from prefopt.acquisition import CoSpar
from prefopt.acquisition.protocol import Strategy
from prefopt.acquisition.strategies import LineCoSparStrategy, make_strategy
from prefopt.data import PreferenceData
from prefopt.exceptions import InputDataError, UnsupportedError
from prefopt.experiments.domains import BoxDomain, GridDomain
from prefopt.experiments.history import History, history_frame
from prefopt.experiments.lockstep import BoxLoop, GridLoop, LockstepLoop
from prefopt.models.presets import GPPreset
from prefopt.random import RunGenerators, make_run_generators

__all__ = ["BoxDomain", "GridDomain", "History", "history_frame", "run_preference_loop"]


def run_preference_loop(
    domain: GridDomain | BoxDomain,
    preset: GPPreset,
    user: object,
    *,
    num_trials: int,
    num_samples: int | None = None,
    buffer_size: int | None = None,
    runs: int | None = None,
    generator: torch.Generator | RunGenerators | Sequence[torch.Generator] | None = None,
    progress: Callable[[int, int], None] | None = None,
    reference_numerics: bool = False,
    strategy: Strategy | str | None = None,
    initial_data: Sequence[PreferenceData] | None = None,
) -> History:
    r"""Run ``R`` simulated studies of one query strategy in lockstep.

    Args:
        domain: A :class:`GridDomain` or :class:`BoxDomain`.
        preset: Fixed GP hyperparameters (:mod:`prefopt.models.presets`).
        user: A ``SimulatedUser``-like object with ``compare_values(values: R x k,
            pairs: R x p x 2, generator=...)`` returning ``comparisons`` and
            ``weights``.
        num_trials: ``T`` executed actions per run (``ceil(T / k)`` iterations of
            ``k`` new actions each).
        num_samples: ``n``; buffer_size: ``b`` of CoSpar and LineCoSpar (the
            default strategies, and those named ``"cospar"``/``"linecospar"``;
            default 1 and 1). Another strategy has its own ``num_new`` and
            ``buffer_size``: given values must equal them.
        runs: ``R`` for a :class:`BoxDomain` (a grid takes it from ``values``).
        generator: One generator per run (a sequence or :class:`RunGenerators`), or
            one generator from which per-run seeds are drawn. Run ``r`` of a batch
            then equals the same run alone with generator ``r``.
        progress: Called as ``progress(iteration, num_iterations)``.
        reference_numerics: Reproduce the reference CoSpar code's silent MAP
            failure (grid only; :mod:`prefopt.experiments.reference_numerics`):
            runs whose data make its L-BFGS-B stop at ``f = 0`` use the Laplace
            state there. ``History.extra["collapsed"]`` records them.
        strategy: The query strategy: None (CoSpar on a grid, LineCoSpar with the
            box's options in a box, with ``n, b``), a name of
            :data:`~prefopt.acquisition.strategies.STRATEGY_NAMES`, or a
            :class:`~prefopt.acquisition.protocol.Strategy`.
        initial_data: Earlier feedback of each run, one
            :class:`~prefopt.data.PreferenceData` per run (e.g. a session's, or
            :meth:`History.preference_data` of a previous loop): the first model
            is built from it. On a grid its datapoints must be grid points.

    Returns:
        The :class:`History`.

    Raises:
        InputDataError: On bad counts, an unknown strategy name, or a query that
            breaks the protocol (wrong shapes, no candidate rows on a grid).
        UnsupportedError: If the strategy does not run on the domain.
    """
    if num_trials < 1:
        raise InputDataError(f"num_trials must be >= 1, got {num_trials}")
    kind = "grid" if isinstance(domain, GridDomain) else "box"
    chosen = _choose_strategy(strategy, domain, num_samples, buffer_size)
    chosen.check_domain(kind)
    if isinstance(domain, GridDomain):
        loop: LockstepLoop = GridLoop(domain, preset, user, chosen)
        loop.reference_numerics = reference_numerics
    else:
        if reference_numerics:
            raise UnsupportedError("reference_numerics reproduces the CoSpar grid code only")
        if runs is None or runs < 1:
            raise InputDataError(f"runs must be >= 1 for a BoxDomain, got {runs}")
        loop = BoxLoop(domain, preset, user, chosen, runs)
    gens = make_run_generators(loop.R, generator)
    return loop.run(num_trials, gens, progress, initial_data)


def _choose_strategy(
    strategy: Strategy | str | None,
    domain: GridDomain | BoxDomain,
    num_samples: int | None,
    buffer_size: int | None,
) -> Strategy:
    """The strategy instance for ``run_preference_loop``'s ``strategy`` argument.

    Raises:
        InputDataError: If ``num_samples`` / ``buffer_size`` are given for a
            strategy that executes or buffers another number of actions (they
            would be silently ignored).
    """
    chosen = _strategy_instance(strategy, domain, num_samples, buffer_size)
    for given, used, name in (
        (num_samples, chosen.num_new, "num_samples"),
        (buffer_size, chosen.buffer_size, "buffer_size"),
    ):
        if given is not None and given != used:
            raise InputDataError(
                f"strategy {chosen.name!r} uses {name} = {used}, got {given}: n and b "
                "are CoSpar's and LineCoSpar's (leave them out for other strategies)"
            )
    return chosen


def _strategy_instance(
    strategy: Strategy | str | None,
    domain: GridDomain | BoxDomain,
    num_samples: int | None,
    buffer_size: int | None,
) -> Strategy:
    box = isinstance(domain, BoxDomain)
    if strategy is None:
        strategy = "linecospar" if box else "cospar"
    n = 1 if num_samples is None else num_samples  # CoSpar's defaults
    nb = 1 if buffer_size is None else buffer_size
    if isinstance(strategy, str):
        if strategy in ("cospar", "linecospar"):
            CoSpar.check_schedule(n, nb)
        if box and strategy == "linecospar":
            assert isinstance(domain, BoxDomain)
            return LineCoSparStrategy(
                n,
                nb,
                coordinate_aligned=domain.coordinate_aligned,
                max_redraws=domain.max_redraws,
            )
        return make_strategy(
            strategy,
            "box" if box else "grid",
            num_samples=n,
            buffer_size=nb,
        )
    if not isinstance(strategy, Strategy):
        raise InputDataError(
            f"strategy must be None, a name or a Strategy, got {type(strategy).__name__}"
        )
    k, b = getattr(strategy, "num_new", None), getattr(strategy, "buffer_size", None)
    if isinstance(k, bool) or not isinstance(k, int) or k < 1:
        raise InputDataError(f"strategy.num_new must be an int >= 1, got {k!r}")
    if isinstance(b, bool) or not isinstance(b, int) or b < 0:
        raise InputDataError(f"strategy.buffer_size must be an int >= 0, got {b!r}")
    return strategy
