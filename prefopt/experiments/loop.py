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

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import pandas as pd
import torch
from torch import Tensor

from prefopt.acquisition import CoSpar, Query
from prefopt.acquisition.protocol import QueryContext, Strategy, stack_queries
from prefopt.acquisition.strategies import LineCoSparStrategy, make_strategy
from prefopt.data import ComparisonKind, PreferenceData
from prefopt.exceptions import InputDataError, UnsupportedError
from prefopt.experiments.reference_numerics import apply_reference_numerics
from prefopt.models import PreferenceGP
from prefopt.models.candidates import CandidateCache, CandidatePrior
from prefopt.models.laplace import LaplaceState
from prefopt.models.presets import GPPreset
from prefopt.random import GeneratorLike, RunGenerators, make_run_generators

__all__ = ["BoxDomain", "GridDomain", "History", "history_frame", "run_preference_loop"]

Utility = Callable[[Tensor], Tensor]


@dataclass
class History:
    r"""What happened in every run and trial (all `R x T` unless noted).

    Attributes:
        points: `R x T x d` executed actions.
        values: Objective value of each executed action.
        normalized: Normalized value of each executed action.
        incumbent_values: Value of the incumbent (posterior-mean argmax) when the
            action was chosen.
        incumbent_normalized: Its normalized value.
        num_preferences: Answered preferences so far (after the trial's iteration).
        num_suggestions: Coactive suggestions so far.
        model: The final batched model.
        extra: Optional `R x T` records (``collapsed`` under reference numerics).
        strategy: Name of the query strategy.
    """

    points: Tensor
    values: Tensor
    normalized: Tensor
    incumbent_values: Tensor
    incumbent_normalized: Tensor
    num_preferences: Tensor
    num_suggestions: Tensor
    model: PreferenceGP | None = None
    extra: dict[str, Tensor] = field(default_factory=dict)
    strategy: str | None = None

    def preference_data(self, run: int) -> PreferenceData:
        """Run ``run``'s feedback as a :class:`~prefopt.data.PreferenceData`.

        The datapoints are the run's model datapoints (the grid, or the registry of
        visited and suggested actions); the comparisons are the answered ones
        (padding rows of weight 0 dropped), with their weights and kinds.

        Raises:
            InputDataError: If the history has no model or ``run`` is out of range.
        """
        if self.model is None:
            raise InputDataError("this History has no model to read the data from")
        R = self.values.shape[0]
        if isinstance(run, bool) or not isinstance(run, int) or not 0 <= run < R:
            raise InputDataError(f"run must be an int in [0, {R}), got {run!r}")
        answered = self.model.weights[run] > 0  # m
        return PreferenceData(
            datapoints=self.model.datapoints[run],
            comparisons=self.model.comparisons[run][answered],
            weights=self.model.weights[run][answered],
            kinds=self.model.kinds[run][answered],
        )


def history_frame(history: History, *, variant: str | None = None) -> pd.DataFrame:
    """Tidy results: one row per run x trial (``trial`` is 1-based).

    Columns ``variant`` (if given) and ``strategy`` (if the history names one)
    come first.
    """
    R, T = history.values.shape
    frame = pd.DataFrame(
        {
            "run": torch.arange(R).repeat_interleave(T).numpy(),
            "trial": torch.arange(1, T + 1).repeat(R).numpy(),
            "value": history.values.reshape(-1).numpy(),
            "normalized_value": history.normalized.reshape(-1).numpy(),
            "incumbent_value": history.incumbent_values.reshape(-1).numpy(),
            "incumbent_normalized_value": history.incumbent_normalized.reshape(-1).numpy(),
            "num_preferences": history.num_preferences.reshape(-1).numpy(),
            "num_suggestions": history.num_suggestions.reshape(-1).numpy(),
        }
    )
    for j in range(history.points.shape[-1]):
        frame[f"x{j}"] = history.points[..., j].reshape(-1).numpy()
    if history.strategy is not None:
        frame.insert(0, "strategy", history.strategy)
    if variant is not None:
        frame.insert(0, "variant", variant)
    return frame


@dataclass
class GridDomain:
    r"""A fixed candidate set with the true utility of every run on it.

    Attributes:
        points: `N x d` candidates.
        values: `R x N` true utility of each run's function on the candidates.
        coactive: Optional rule ``(executed: R x k long, generator) -> feedback``
            in grid indices (e.g. ``CoSparGradientFeedback``).
    """

    points: Tensor
    values: Tensor
    coactive: Callable[..., object] | None = None


@dataclass
class BoxDomain:
    r"""A box explored by lines (LineCoSpar).

    Attributes:
        bounds: `2 x d` box.
        step: `d` line step.
        utility: Batched true utility, `R x k x d -> R x k`.
        optimum: `R` true optimal values (for normalization ``v / optimum`` unless
            ``normalize`` is given).
        normalize: Optional map of values `R x k` to normalized values.
        coactive: Optional rule ``(X: R x k x d, generator) -> feedback`` on points.
        coordinate_aligned, snap, max_redraws: Options of :class:`LineCoSpar`
            (``max_redraws = 50``: POLAR's redraw of repeated actions).
    """

    bounds: Tensor
    step: Tensor
    utility: Utility
    optimum: Tensor
    normalize: Callable[[Tensor], Tensor] | None = None
    coactive: Callable[..., object] | None = None
    coordinate_aligned: bool = False
    snap: bool = False
    max_redraws: int = 0


class _Data:
    """Comparison slots of all runs: `R x m x 2` indices, weights, kinds.

    New answers fill each run's free (weight-0) slots before ``m`` grows, so
    ``m`` tracks the largest number of answered comparisons over runs. With a
    shared prior covariance ``K`` of the index space (a grid), the Gram matrix
    :math:`\tilde A K \tilde A^\top` is updated row by row as slots change.
    """

    def __init__(self, R: int, likelihood: object, K: Tensor | None = None) -> None:
        self.R, self.likelihood, self.K = R, likelihood, K
        self.comps = torch.zeros(R, 0, 2, dtype=torch.long)
        self.weights = torch.zeros(R, 0, dtype=torch.float64)
        self.kinds = torch.zeros(R, 0, dtype=torch.long)
        self.gram = torch.zeros(R, 0, 0, dtype=torch.float64) if K is not None else None
        # K rows of the comparisons (R x m x N), kept while R m <= N: then the model
        # reads posterior means and samples from them instead of the full K
        self.rows = torch.zeros(R, 0, K.shape[-1], dtype=torch.float64) if K is not None else None
        self.version = 0  # bumped whenever a slot is written

    def add(self, comps: Tensor, weights: Tensor, kind: ComparisonKind) -> None:
        """Write the rows with positive weight into free slots (`R x k` new rows)."""
        active = weights > 0  # R x k
        if not bool(active.any()):
            return
        free = self.weights <= 0  # R x m
        need = int((active.sum(1) - free.sum(1)).clamp_min(0).max())
        if need:
            self._grow(need)
            free = self.weights <= 0
        k = comps.shape[1]
        slots = torch.argsort((~free).to(torch.int8), dim=1, stable=True)[:, :k]  # R x k
        rank = (active.cumsum(1) - 1).clamp_min(0)  # R x k
        target = slots.gather(1, rank)  # R x k, slot of each new row
        rows = torch.arange(self.R).unsqueeze(-1).expand(-1, k)[active]
        cols = target[active]
        self.comps[rows, cols] = comps[active]
        self.weights[rows, cols] = weights[active].to(torch.float64)
        self.kinds[rows, cols] = int(kind)
        self.version += 1
        if self.gram is not None:
            self._update_gram(rows, cols)

    def _grow(self, extra: int) -> None:
        R = self.R
        self.comps = torch.cat([self.comps, torch.zeros(R, extra, 2, dtype=torch.long)], 1)
        self.weights = torch.cat([self.weights, torch.zeros(R, extra, dtype=torch.float64)], 1)
        self.kinds = torch.cat([self.kinds, torch.zeros(R, extra, dtype=torch.long)], 1)
        if self.gram is not None:
            m = self.gram.shape[-1]
            g = torch.zeros(R, m + extra, m + extra, dtype=torch.float64)
            g[:, :m, :m] = self.gram
            self.gram = g
        if self.rows is not None:
            if R * (self.rows.shape[1] + extra) > self.rows.shape[2]:
                self.rows = None  # too many comparisons: the model uses K itself
            else:
                pad = self.rows.new_zeros(R, extra, self.rows.shape[2])
                self.rows = torch.cat([self.rows, pad], 1)

    def _update_gram(self, rows: Tensor, cols: Tensor) -> None:
        assert self.K is not None and self.gram is not None
        inv_s = 1.0 / self.likelihood.scale(self.kinds)  # type: ignore[attr-defined]
        w, l = self.comps[..., 0], self.comps[..., 1]  # R x m
        cw, cl = w[rows, cols], l[rows, cols]  # c changed slots
        # K rows of the changed comparisons against every slot of their run
        Kw, Kl = self.K[cw], self.K[cl]  # c x N
        aw, al = w[rows], l[rows]  # c x m
        new = Kw.gather(1, aw) - Kw.gather(1, al) - Kl.gather(1, aw) + Kl.gather(1, al)
        new = new * inv_s[rows] * inv_s[rows, cols].unsqueeze(-1)  # c x m
        self.gram[rows, cols, :] = new
        self.gram[rows, :, cols] = new
        if self.rows is not None:
            self.rows[rows, cols] = (Kw - Kl) * inv_s[rows, cols].unsqueeze(-1)


def run_preference_loop(
    domain: GridDomain | BoxDomain,
    preset: GPPreset,
    user: object,
    *,
    num_trials: int,
    num_samples: int = 1,
    buffer_size: int = 1,
    runs: int | None = None,
    generator: torch.Generator | RunGenerators | Sequence[torch.Generator] | None = None,
    progress: Callable[[int, int], None] | None = None,
    reference_numerics: bool = False,
    strategy: Strategy | str | None = None,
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
            default strategies, and those named ``"cospar"``/``"linecospar"``).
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
        loop: _LoopBase = _GridLoop(domain, preset, user, chosen)
        loop.reference_numerics = reference_numerics
    else:
        if reference_numerics:
            raise UnsupportedError("reference_numerics reproduces the CoSpar grid code only")
        if runs is None or runs < 1:
            raise InputDataError(f"runs must be >= 1 for a BoxDomain, got {runs}")
        loop = _BoxLoop(domain, preset, user, chosen, runs)
    return loop.run(num_trials, make_run_generators(loop.R, generator), progress)


def _choose_strategy(
    strategy: Strategy | str | None,
    domain: GridDomain | BoxDomain,
    num_samples: int,
    buffer_size: int,
) -> Strategy:
    """The strategy instance for ``run_preference_loop``'s ``strategy`` argument."""
    box = isinstance(domain, BoxDomain)
    if strategy is None:
        strategy = "linecospar" if box else "cospar"
    if isinstance(strategy, str):
        if strategy in ("cospar", "linecospar"):
            CoSpar.check_schedule(num_samples, buffer_size)
        if box and strategy == "linecospar":
            assert isinstance(domain, BoxDomain)
            return LineCoSparStrategy(
                num_samples,
                buffer_size,
                coordinate_aligned=domain.coordinate_aligned,
                max_redraws=domain.max_redraws,
            )
        return make_strategy(
            strategy,
            "box" if box else "grid",
            num_samples=num_samples,
            buffer_size=buffer_size,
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


class _LoopBase:
    n: int
    b: int
    R: int
    kernel: object
    reference_numerics: bool = False
    collapsed: Tensor

    def __init__(self, preset: GPPreset, user: object, strategy: Strategy) -> None:
        self.preset, self.user, self.strategy = preset, user, strategy
        self.n, self.b = strategy.num_new, strategy.buffer_size
        self.likelihood = preset.likelihood()
        self.warm_state: LaplaceState | None = None  # the last model's mode (see warm)

    def run(
        self, T: int, generator: RunGenerators, progress: Callable[[int, int], None] | None
    ) -> History:
        iters = -(-T // self.n)
        keys = (
            "points",
            "values",
            "normalized",
            "incumbent_values",
            "incumbent_normalized",
            "num_preferences",
            "num_suggestions",
            "collapsed",
        )
        rec: dict[str, list[Tensor]] = {k: [] for k in keys}
        self.collapsed = torch.zeros(self.R, dtype=torch.bool)
        self.data = _Data(self.R, self.likelihood, self.shared_K())
        self.history_idx: list[Tensor] = []  # executed actions (domain indices), R x 1 each
        model = self.make_model(None)
        built = self.model_version()
        for it in range(iters):
            query, inc_v, inc_vn = self.ask(model, generator)
            new_idx = self.executed_indices(query)  # R x n
            buf_idx = self.buffer_indices()  # R x b'
            items_idx = torch.cat([new_idx, buf_idx], dim=1)  # R x (n + b')
            values = self.values(items_idx)
            pairs, mask = self.asked_pairs(query, buf_idx.shape[1])
            ans = self.user.compare_values(values, pairs, generator=generator)  # type: ignore[attr-defined]
            comps = items_idx.gather(1, ans.comparisons.reshape(self.R, -1)).view(self.R, -1, 2)
            self.data.add(comps, ans.weights * mask, ComparisonKind.PREFERENCE)
            self.coactive(new_idx, query.points, generator)
            for j in range(self.n):
                self.history_idx.append(new_idx[:, j : j + 1])
            v = values[:, : self.n]
            rec["points"].append(query.points)
            rec["values"].append(v)
            rec["normalized"].append(self.normalize(v))
            rec["incumbent_values"].append(inc_v.unsqueeze(-1).expand(-1, self.n))
            rec["incumbent_normalized"].append(inc_vn.unsqueeze(-1).expand(-1, self.n))
            w, k = self.data.weights, self.data.kinds
            npref = ((w > 0) & (k == ComparisonKind.PREFERENCE)).sum(-1)
            nsug = ((w > 0) & (k == ComparisonKind.COACTIVE)).sum(-1)
            rec["num_preferences"].append(npref.unsqueeze(-1).expand(-1, self.n))
            rec["num_suggestions"].append(nsug.unsqueeze(-1).expand(-1, self.n))
            rec["collapsed"].append(self.collapsed.unsqueeze(-1).expand(-1, self.n))
            if self.model_version() != built:  # else: no new data, the model is current
                model = self.make_model(self.warm(model))
                built = self.model_version()
            if progress is not None:
                progress(it + 1, iters)
        out = {k: torch.cat(v, dim=1)[:, :T] for k, v in rec.items()}
        extra = {"collapsed": out["collapsed"]} if self.reference_numerics else {}
        return History(
            **{k: v for k, v in out.items() if k != "collapsed"},
            model=model,
            extra=extra,
            strategy=getattr(self.strategy, "name", type(self.strategy).__name__),
        )

    def propose(self, context: QueryContext) -> Query:
        """The strategy's query, run by run for strategies that cannot batch; validated."""
        if self.strategy.batched:
            query = self.strategy.propose(context)
        else:
            query = stack_queries(
                [
                    self.strategy.propose(context.run(r, self.run_model(context.model, r)))
                    for r in range(self.R)
                ]
            )
        d = context.candidates.shape[-1]
        name = getattr(self.strategy, "name", type(self.strategy).__name__)
        if query.points.shape != (self.R, self.n, d):
            raise InputDataError(
                f"strategy {name!r} must return `R x k x d` = {(self.R, self.n, d)} points "
                f"(k = its num_new), got {tuple(query.points.shape)}"
            )
        items = query.items.shape[-2]
        p = query.pairs
        if p.shape[:1] != (self.R,) or p.shape[-1] != 2 or query.pair_mask.shape != p.shape[:-1]:
            raise InputDataError(
                f"strategy {name!r} must return `R x p x 2` pairs and an `R x p` mask, got "
                f"{tuple(p.shape)} and {tuple(query.pair_mask.shape)}"
            )
        if p.numel() and (int(p.min()) < 0 or int(p.max()) >= items):
            raise InputDataError(f"strategy {name!r} returned pairs outside its {items} items")
        return query

    def run_model(self, model: Any, r: int) -> PreferenceGP:
        """Run ``r``'s model alone (unbatched, same hyperparameters and data).

        A run without comparisons gets one padding comparison (weight 0), which
        leaves the model unchanged: the posterior at batched inputs needs ``m >= 1``.
        """
        comps, weights, kinds = model.comparisons[r], model.weights[r], model.kinds[r]
        if comps.shape[0] == 0:
            comps = comps.new_zeros(1, 2)
            weights, kinds = weights.new_zeros(1), kinds.new_zeros(1)
        return PreferenceGP(
            model.datapoints[r],
            comps,
            weights=weights,
            kinds=kinds,
            covar_module=self.kernel,
            likelihood=self.likelihood,
            nugget=self.preset.nugget,
            newton_tol=1e-6,
        ).eval()

    def asked_pairs(self, query: Query, num_buffer: int) -> tuple[Tensor, Tensor]:
        """The query's pairs (`R x p x 2`) and mask (`R x p`) over ``[new..., buffered...]``.

        A strategy may pad a buffer of ``b' < b`` actions (the first iterations) on
        the left to ``b`` masked slots (as CoSpar does); the loop's items have no padding, so the
        pairs that involve a padding slot are dropped and the later buffer slots
        renumbered (the same for every run, which all have ``b'`` buffered actions).
        """
        pad = query.items.shape[-2] - query.num_new - num_buffer
        if pad <= 0:
            return query.pairs, query.pair_mask
        pattern = query.pairs.reshape(-1, *query.pairs.shape[-2:])[0]  # p x 2, shared
        keep = ((pattern < self.n) | (pattern >= self.n + pad)).all(-1)
        pattern = torch.where(pattern >= self.n + pad, pattern - pad, pattern)[keep]
        return pattern.expand(self.R, -1, 2), query.pair_mask[..., keep]

    def buffer_indices(self) -> Tensor:
        if self.b == 0 or not self.history_idx:
            return torch.zeros(self.R, 0, dtype=torch.long)
        return torch.cat(self.history_idx[-self.b :], dim=1)

    def warm(self, previous: PreferenceGP | None) -> Tensor | None:
        if previous is None:
            return None
        self.warm_state = previous.laplace_state()  # its factor, bordered, for the next
        beta = self.warm_state.beta
        extra = self.data.comps.shape[1] - beta.shape[-1]
        return torch.cat([beta, beta.new_zeros(self.R, extra)], dim=-1)

    def model_version(self) -> object:
        """Changes whenever the model of the next iteration would differ."""
        return self.data.version

    def model_options(self, warm: Tensor | None) -> dict[str, Any]:
        """The :class:`PreferenceGP` options both domains share."""
        return dict(
            weights=self.data.weights,
            kinds=self.data.kinds,
            covar_module=self.kernel,
            likelihood=self.likelihood,
            nugget=self.preset.nugget,
            warm_start=warm,
            newton_tol=1e-6,
        )

    def cache(self, warm: Tensor | None) -> CandidateCache:
        """What the next model reuses: the previous mode (with a warm start)."""
        return CandidateCache(warm_state=self.warm_state if warm is not None else None)

    # domain-specific
    def shared_K(self) -> Tensor | None:
        return None

    def make_model(self, warm: Tensor | None) -> PreferenceGP:
        raise NotImplementedError

    def ask(self, model: PreferenceGP, generator: GeneratorLike) -> tuple:
        raise NotImplementedError

    def executed_indices(self, query: Query) -> Tensor:
        raise NotImplementedError

    def values(self, idx: Tensor) -> Tensor:
        raise NotImplementedError

    def normalize(self, v: Tensor) -> Tensor:
        raise NotImplementedError

    def coactive(self, idx: Tensor, points: Tensor, generator: GeneratorLike) -> None:
        raise NotImplementedError


class _GridLoop(_LoopBase):
    def __init__(
        self, domain: GridDomain, preset: GPPreset, user: object, strategy: Strategy
    ) -> None:
        super().__init__(preset, user, strategy)
        self.domain = domain
        self.R, self.N = domain.values.shape
        d = domain.points.shape[-1]
        self.kernel = preset.covar_module(d)
        probe = PreferenceGP(
            domain.points,
            torch.zeros(0, 2, dtype=torch.long),
            covar_module=self.kernel,
            likelihood=self.likelihood,
            nugget=preset.nugget,
        )
        self.prior = CandidatePrior.compute(probe, domain.points)
        self.index = torch.arange(self.N)
        self.current = CandidateCache(prior=self.prior)
        lo = domain.values.amin(-1, keepdim=True)
        hi = domain.values.amax(-1, keepdim=True)
        self.lo, self.span = lo, (hi - lo).clamp_min(1e-300)

    def shared_K(self) -> Tensor | None:
        return self.prior.covariance

    def make_model(self, warm: Tensor | None) -> PreferenceGP:
        X = self.domain.points.expand(self.R, *self.domain.points.shape)
        self.current = CandidateCache(
            prior=self.prior,
            index=self.index.expand(self.R, self.N),
            gram=self.data.gram,
            rows=self.data.rows,
            warm_state=self.cache(warm).warm_state,
        )
        model = PreferenceGP(
            X, self.data.comps, **self.model_options(warm), candidates=self.current
        ).eval()
        if self.reference_numerics:
            self.collapsed = apply_reference_numerics(model, self.N)
        return model

    def ask(self, model: PreferenceGP, generator: GeneratorLike) -> tuple:
        buf = self.domain.points[self.buffer_indices()]  # R x b' x d
        context = QueryContext(
            model, self.domain.points, None, None, None, False, buf, generator, self.current
        )
        query = self.propose(context)
        if query.candidate_indices is None:
            raise InputDataError(
                "on a grid a strategy must return the candidate rows it chose "
                "(Query.candidate_indices), got None"
            )
        mean = model.candidate_mean()  # R x N
        inc = mean.argmax(-1, keepdim=True)  # R x 1
        inc_v = self.domain.values.gather(-1, inc).squeeze(-1)
        return query, inc_v, self.normalize(inc_v.unsqueeze(-1)).squeeze(-1)

    def executed_indices(self, query: Query) -> Tensor:
        assert query.candidate_indices is not None  # checked in ask
        return query.candidate_indices

    def values(self, idx: Tensor) -> Tensor:
        return self.domain.values.gather(-1, idx)

    def normalize(self, v: Tensor) -> Tensor:
        return (v - self.lo) / self.span

    def coactive(self, idx: Tensor, points: Tensor, generator: GeneratorLike) -> None:
        if self.domain.coactive is None:
            return
        fb = self.domain.coactive(idx, generator=generator)
        self.data.add(fb.index_comparisons(), fb.weights, ComparisonKind.COACTIVE)  # type: ignore[attr-defined]


class _BoxLoop(_LoopBase):
    def __init__(
        self, domain: BoxDomain, preset: GPPreset, user: object, strategy: Strategy, R: int
    ) -> None:
        super().__init__(preset, user, strategy)
        self.domain, self.R = domain, R
        d = domain.bounds.shape[-1]
        self.kernel = preset.covar_module(d)
        center = domain.bounds.mean(0)
        self.registry = center.expand(R, 1, d).clone()  # slot 0: unused placeholder
        self.valid = torch.zeros(R, 1, dtype=torch.bool)
        self.count = torch.ones(R, dtype=torch.long)

    def model_version(self) -> object:
        return (self.data.version, self.registry.shape[-2], int(self.count.sum()))

    def make_model(self, warm: Tensor | None) -> PreferenceGP:
        return PreferenceGP(
            self.registry, self.data.comps, **self.model_options(warm), candidates=self.cache(warm)
        ).eval()

    def ask(self, model: PreferenceGP, generator: GeneratorLike) -> tuple:
        buf = self.registry.gather(
            1, self.buffer_indices().unsqueeze(-1).expand(-1, -1, self.registry.shape[-1])
        )
        dom = self.domain
        context = QueryContext(
            model, self.registry, self.valid, dom.bounds, dom.step, dom.snap, buf, generator
        )
        query = self.propose(context)
        incumbent = getattr(query, "incumbent", None)  # LineCoSpar's, drawn with its line
        if incumbent is None:
            incumbent = self.incumbent(model)
        inc_v = self.domain.utility(incumbent.unsqueeze(-2)).squeeze(-1)
        return query, inc_v, self.normalize(inc_v.unsqueeze(-1)).squeeze(-1)

    def incumbent(self, model: PreferenceGP) -> Tensor:
        """Posterior-mean argmax over each run's visited actions (`R x d`; the box's center
        before any action)."""
        with torch.no_grad():
            mean = model.posterior(self.registry).mean.squeeze(-1)  # R x V
        mean = mean.masked_fill(~self.valid, float("-inf"))
        best = mean.argmax(-1)  # R
        x = self.registry[torch.arange(self.R), best]  # R x d
        center = self.domain.bounds.mean(0).expand_as(x)
        return torch.where(self.valid.any(-1, keepdim=True), x, center)

    def executed_indices(self, query: Query) -> Tensor:
        return self.register(query.points)

    def register(self, points: Tensor, mask: Tensor | None = None) -> Tensor:
        """Registry indices of `R x k x d` points, appending new ones (one index space).

        Where ``mask`` (`R x k`) is False nothing is registered and 0 is returned.
        """
        if mask is None:
            mask = torch.ones(points.shape[:2], dtype=torch.bool)
        out = []
        for j in range(points.shape[1]):
            p, use = points[:, j], mask[:, j]  # R x d, R
            eq = (self.registry == p.unsqueeze(1)).all(-1) & self.valid  # R x V
            found = eq.any(-1)
            new = use & ~found
            idx = torch.where(found, eq.to(torch.int8).argmax(-1), self.count)
            if bool(new.any()):
                self._grow(int(self.count.max()) + 1)
                rows = torch.arange(self.R)[new]
                self.registry[rows, self.count[new]] = p[new]
                self.valid[rows, self.count[new]] = True
                self.count = self.count + new.long()
            out.append(torch.where(use, idx, torch.zeros_like(idx)))
        return torch.stack(out, dim=1)

    def _grow(self, size: int) -> None:
        V = self.registry.shape[1]
        if size <= V:
            return
        extra = size - V
        pad = self.registry[:, :1].expand(-1, extra, -1)
        self.registry = torch.cat([self.registry, pad], dim=1)
        self.valid = torch.cat([self.valid, torch.zeros(self.R, extra, dtype=torch.bool)], 1)

    def values(self, idx: Tensor) -> Tensor:
        d = self.registry.shape[-1]
        X = self.registry.gather(1, idx.unsqueeze(-1).expand(*idx.shape, d))
        return self.domain.utility(X)

    def normalize(self, v: Tensor) -> Tensor:
        if self.domain.normalize is not None:
            return self.domain.normalize(v)
        return v / self.domain.optimum.unsqueeze(-1)

    def coactive(self, idx: Tensor, points: Tensor, generator: GeneratorLike) -> None:
        if self.domain.coactive is None:
            return
        fb = self.domain.coactive(points, generator=generator)
        s_idx = self.register(fb.suggested, fb.mask)  # type: ignore[attr-defined]
        comps = torch.stack([s_idx, idx], dim=-1)  # R x k x 2: suggested ≻ executed
        self.data.add(comps, fb.weights, ComparisonKind.COACTIVE)  # type: ignore[attr-defined]
