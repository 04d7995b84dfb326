r"""The strategy protocol of the preference loop: what a strategy receives and returns.

Every iteration of :func:`~prefopt.experiments.loop.run_preference_loop` hands
its strategy one :class:`QueryContext` and executes the :class:`Query` that
comes back. A strategy is a :class:`Strategy` subclass with

- ``num_new``: the ``k`` actions it executes per iteration (the same every
  iteration), and ``buffer_size``: the ``b`` most recently executed actions it
  wants to see (0: none);
- ``propose(context) -> Query``: the ``k`` actions (``Query.points``) and the
  pairs to ask about, indices into ``[new actions..., buffered actions...]``;
- ``batched``: whether ``propose`` handles a model batched over runs. A
  strategy with ``batched = False`` is called once per run with that run's
  unbatched model, candidates, buffer and generator, and the loop stacks the
  queries: the interface is the same;
- ``domains``: where it applies, ``"grid"`` (a fixed candidate set) and/or
  ``"box"`` (a box explored through a registry of visited actions).

On a grid the query must say which candidates it chose
(``Query.candidate_indices``); in a box any point of the box may be executed.

Example:
    >>> class Greedy(Strategy):
    ...     num_new, buffer_size = 1, 1
    ...     def propose(self, context):
    ...         mean = context.model.posterior(context.candidates).mean.squeeze(-1)
    ...         idx = mean.argmax(-1, keepdim=True)  # R x 1
    ...         return pair_with_buffer(context, idx)
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, replace
from typing import Any, ClassVar

import torch
from botorch.models.model import Model
from torch import Tensor

from prefopt import random as prandom
from prefopt.acquisition.base import Query
from prefopt.acquisition.candidates import snap_to_grid
from prefopt.exceptions import InputDataError, UnsupportedError
from prefopt.random import GeneratorLike, RunGenerators

__all__ = ["QueryContext", "Strategy", "box_candidates", "pair_with_buffer", "stack_queries"]


@dataclass(frozen=True)
class QueryContext:
    r"""What a strategy receives in one iteration of the loop (``R`` runs).

    Attributes:
        model: The utility model, a BoTorch ``Model`` with ``batch_shape = R``
            (``()`` in a per-run call).
        candidates: On a grid: `N x d` candidates shared by every run. In a box:
            `R x V x d` each run's visited actions (padded; see
            ``candidate_mask``), possibly with ``V = 0`` rows.
        candidate_mask: `R x V` bool, False for padding rows (box only).
        bounds: `2 x d` box (None on a grid).
        step: `d` line step of the box (LineCoSpar; None on a grid).
        snap: Whether box actions are rounded to ``lb + k * step``.
        buffer: `R x b' x d` the ``b' <= buffer_size`` most recently executed
            actions, most recent last (``b' = 0`` at the start).
        generator: One generator per run (:class:`~prefopt.random.RunGenerators`;
            a single ``torch.Generator`` in a per-run call). Every random draw
            must come from it, so run ``r`` of a batch equals that run alone.
        cache: The loop's :class:`~prefopt.models.candidates.CandidateCache` of
            the grid (prior factor, rows) for samplers that can use it; None in a box.
    """

    model: Model
    candidates: Tensor
    candidate_mask: Tensor | None
    bounds: Tensor | None
    step: Tensor | None
    snap: bool
    buffer: Tensor
    generator: GeneratorLike
    cache: Any = None

    @property
    def domain(self) -> str:
        """``"grid"`` or ``"box"``."""
        return "grid" if self.bounds is None else "box"

    @property
    def num_runs(self) -> int:
        """``R`` (1 in a per-run call)."""
        return int(torch.Size(self.model.batch_shape).numel())

    def run(self, r: int, model: Model) -> QueryContext:
        """The context of run ``r`` alone, with its unbatched ``model``."""
        gen = self.generator
        g = gen[r] if isinstance(gen, RunGenerators) else gen
        return replace(
            self,
            model=model,
            candidates=self.candidates if self.bounds is None else self.candidates[r],
            candidate_mask=None if self.candidate_mask is None else self.candidate_mask[r],
            buffer=self.buffer[r],
            generator=g,
            cache=None,
        )


class Strategy(ABC):
    """A query strategy the loop can run (see the module docstring for the protocol).

    Attributes:
        name: Name in results tables (``strategy`` column).
        num_new: Actions executed per iteration (``k >= 1``).
        buffer_size: Recently executed actions the strategy compares against.
        batched: Whether :meth:`propose` takes a model batched over runs.
        domains: ``"grid"`` and/or ``"box"``.
    """

    name: str = "custom"
    num_new: int = 2
    buffer_size: int = 0
    batched: bool = True
    domains: ClassVar[tuple[str, ...]] = ("grid", "box")

    @abstractmethod
    def propose(self, context: QueryContext) -> Query:
        """Choose the actions to execute and the pairs to ask about.

        Args:
            context: The :class:`QueryContext` of this iteration.

        Returns:
            A :class:`~prefopt.acquisition.base.Query` with `R x k x d` points
            (`k x d` in a per-run call) and pairs into ``[new..., buffer...]``.
        """

    def check_domain(self, domain: str) -> None:
        """Raise :class:`~prefopt.exceptions.UnsupportedError` unless ``domain`` is supported."""
        if domain not in self.domains:
            raise UnsupportedError(
                f"strategy {self.name!r} runs on {' and '.join(self.domains)} domains, "
                f"not on a {domain}"
            )


def pair_with_buffer(context: QueryContext, indices: Tensor) -> Query:
    r"""A query executing candidates ``indices`` and comparing them with each other and the buffer.

    A helper for hand-written grid strategies: the pairs are every pair of new
    actions, then every (new, buffered) pair, as CoSpar asks; identical actions
    are not asked.

    Args:
        context: The iteration's context (grid: `N x d` candidates).
        indices: `R x k` long rows of ``context.candidates``.

    Returns:
        The :class:`Query`.
    """
    from prefopt.acquisition.posterior_sampling import cospar_pairs

    if context.bounds is not None:
        raise UnsupportedError("pair_with_buffer picks grid rows; use it on grid domains")
    cand = context.candidates
    points = cand[indices]  # R x k x d
    buf = context.buffer.to(points)  # R x b' x d
    k, b = points.shape[-2], buf.shape[-2]
    items = torch.cat([points, buf], dim=-2)  # R x (k + b') x d
    pairs = cospar_pairs(k, b)  # p x 2
    first, second = items[..., pairs[:, 0], :], items[..., pairs[:, 1], :]
    mask = (first != second).any(-1)  # R x p
    return Query(
        points=points,
        candidate_indices=indices,
        items=items,
        pairs=pairs.expand(*points.shape[:-2], -1, 2),
        pair_mask=mask,
    )


def box_candidates(
    context: QueryContext, num_random: int, *, generator: GeneratorLike = None
) -> tuple[Tensor, Tensor]:
    r"""A discrete candidate set in a box: the visited actions and uniform random points.

    Discrete strategies (DPS, EUBO, random pairs) run in a box on this set; the
    random points are drawn from each run's generator (snapped to the step grid
    when the box snaps).

    Args:
        context: A box context (`R x V x d` visited actions, `R x V` mask).
        num_random: ``S >= 1`` uniform points per run.
        generator: Defaults to ``context.generator``.

    Returns:
        ``(candidates, mask)``: `R x (V + S) x d` and `R x (V + S)` bool
        (`(V + S) x d` and `V + S` in a per-run call).
    """
    if context.bounds is None:
        raise UnsupportedError("box_candidates needs a box domain")
    if isinstance(num_random, bool) or not isinstance(num_random, int) or num_random < 1:
        raise InputDataError(f"num_random must be an int >= 1, got {num_random!r}")
    gen = context.generator if generator is None else generator
    lb, ub = context.bounds
    visited = context.candidates
    batch, d = visited.shape[:-2], visited.shape[-1]
    u = prandom.rand((*batch, num_random, d), gen)  # R x S x d
    pts = lb + (ub - lb) * u
    if context.snap and context.step is not None:
        pts = snap_to_grid(pts, context.bounds, context.step)
    vmask = (
        torch.ones(visited.shape[:-1], dtype=torch.bool)
        if context.candidate_mask is None
        else context.candidate_mask
    )
    cand = torch.cat([visited.to(pts), pts], dim=-2)  # R x (V + S) x d
    mask = torch.cat([vmask, torch.ones(*batch, num_random, dtype=torch.bool)], dim=-1)
    return cand, mask


def stack_queries(queries: list[Query]) -> Query:
    """Stack the per-run queries of an unbatched strategy into one `R x ...` query."""
    if not queries:
        raise InputDataError("stack_queries needs at least one query")
    idx = [q.candidate_indices for q in queries if q.candidate_indices is not None]
    return Query(
        points=torch.stack([q.points for q in queries]),
        candidate_indices=torch.stack(idx) if len(idx) == len(queries) else None,
        items=torch.stack([q.items for q in queries]),
        pairs=torch.stack([q.pairs for q in queries]),
        pair_mask=torch.stack([q.pair_mask for q in queries]),
    )
