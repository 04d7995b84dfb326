r"""LineCoSpar: CoSpar restricted to the visited actions plus a random line.

Each iteration (POLAR / thesis semantics, ``docs/algorithms.md`` §3.1):

1. the incumbent :math:`x_{best}` is the argmax of the posterior mean over the
   visited actions :math:`W` (a uniformly random point of the box before any
   feedback);
2. a random line :math:`L` through :math:`x_{best}` is built with the
   per-dimension step (see :func:`~prefopt.acquisition.candidates.random_line_candidates`);
   :math:`x_{best}` is on it and a new line is drawn every iteration;
3. CoSpar's selection runs on joint posterior samples over :math:`W \cup L`.

Repeated actions are allowed by default, as in the reference Python code and
the thesis. With ``max_redraws > 0`` a draw whose argmax repeats a buffered
action or an action already chosen this iteration is redrawn, as POLAR's
``ThompsonSampling.m`` does (up to 50 draws per iteration there; after that
the draw is kept, ``docs/algorithms.md`` §1.3).

The visited actions are the caller's registry of distinct actions keyed by
their coordinates (e.g. the model's datapoints), so there is one index space.

.. [Tucker2020linecospar] M. Tucker, M. Cheng, E. Novoseller, et al.
   Human preference-based learning for high-dimensional optimization of
   exoskeleton walking gaits. IROS 2020.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
from botorch.models.model import Model
from torch import Tensor

from prefopt import random as prandom
from prefopt.acquisition.base import Query, QueryStrategy
from prefopt.acquisition.candidates import (
    check_bounds,
    check_in_box,
    random_line_candidates,
    snap_to_grid,
)
from prefopt.acquisition.posterior_sampling import CoSpar, select_argmax
from prefopt.data import check_step, validate_points
from prefopt.exceptions import InputDataError
from prefopt.models.sampling import joint_samples
from prefopt.validation import check_strategy_call

__all__ = ["LineCoSpar", "LineQuery"]


@dataclass(frozen=True)
class LineQuery(Query):
    """A :class:`Query` with the line it was drawn on.

    Attributes:
        incumbent: `batch x d` the posterior-mean argmax the line goes through.
        line: `batch x L x d` line points; line_mask: `batch x L` bool.
    """

    incumbent: Tensor | None = None
    line: Tensor | None = None
    line_mask: Tensor | None = None


def _without_repeats(
    samples: Tensor,
    cand: Tensor,
    cmask: Tensor,
    buffer: Tensor | None,
    buffer_mask: Tensor | None,
    n: int,
    b: int,
) -> Tensor:
    r"""Keep ``n`` of ``S`` draws, skipping draws whose argmax repeats an action.

    Slot ``i`` takes the first unused draw whose argmax is neither one of the
    last ``b`` buffered actions nor an action of slots ``< i``; draws from
    position ``S - n`` on are kept whatever they are (POLAR's try limit).

    Args:
        samples: `S x batch x N` joint draws; cand: `batch x N x d`; cmask: `batch x N`.
        buffer, buffer_mask: As :func:`select_argmax`.
        n: Draws to keep. b: Buffer size.

    Returns:
        `n x batch x N` draws.
    """
    S, N, d = samples.shape[0], cand.shape[-2], cand.shape[-1]
    batch = cand.shape[:-2]
    idx = samples.masked_fill(~cmask, float("-inf")).argmax(-1)  # S x batch
    pts = cand.unsqueeze(0).expand(S, *cand.shape)
    pts = pts.gather(-2, idx[..., None, None].expand(S, *batch, 1, d)).squeeze(-2)  # S x batch x d
    taken: list[Tensor] = []  # batch x d each, actions that must not repeat
    if b > 0 and buffer is not None and buffer.shape[-2] > 0:
        buf = buffer[..., -b:, :].to(pts).expand(*batch, -1, d)
        bmask = (
            torch.ones(buf.shape[:-1], dtype=torch.bool)
            if buffer_mask is None
            else buffer_mask[..., -b:].expand(*batch, -1)
        )
        # masked buffer slots get NaN coordinates, equal to nothing
        taken += list(torch.where(bmask.unsqueeze(-1), buf, float("nan")).unbind(-2))
    pos = torch.arange(S).view(S, *([1] * len(batch)))  # S x 1...
    next_free = torch.zeros(batch, dtype=torch.long)
    chosen = []
    for _ in range(n):
        repeat = torch.zeros(S, *batch, dtype=torch.bool)
        for t in taken:
            repeat |= (pts == t).all(-1)
        ok = (pos >= next_free) & (~repeat | (pos >= S - n))  # S x batch
        first = ok.to(torch.int8).argmax(0)  # batch
        chosen.append(first)
        next_free = first + 1
        taken.append(pts.gather(0, first[None, ..., None].expand(1, *batch, d)).squeeze(0))
    sel = torch.stack(chosen)  # n x batch
    return samples.gather(0, sel.unsqueeze(-1).expand(n, *batch, N))


class LineCoSpar(QueryStrategy):
    r"""LineCoSpar with ``n`` samples, a buffer of ``b`` and a step per dimension.

    Example:
        >>> strategy = LineCoSpar(model, bounds, step=0.1, num_samples=1, buffer_size=1)
        >>> query = strategy(visited, buffer=last, generator=g)
    """

    def __init__(
        self,
        model: Model,
        bounds: Tensor,
        step: float | Tensor,
        num_samples: int = 1,
        buffer_size: int = 1,
        *,
        coordinate_aligned: bool = False,
        snap: bool = False,
        max_redraws: int = 0,
    ) -> None:
        r"""Create the strategy.

        Args:
            model: The utility model (posterior over the visited actions and lines).
            bounds: `2 x d` box of actions.
            step: Per-dimension step :math:`\delta` (scalar or `d`).
            num_samples: ``n``. buffer_size: ``b`` (as :class:`CoSpar`).
            coordinate_aligned: Lines along a random coordinate axis.
            snap: Round line points to the grid ``lb + k * step`` (POLAR snaps to
                its action grid; the reference Python code does not).
            max_redraws: Extra posterior draws allowed per iteration to avoid
                repeating a buffered or already chosen action (0: repeats allowed,
                the reference Python code; 50: POLAR).

        Raises:
            InputDataError: If ``step`` is not positive or ``max_redraws < 0``.
        """
        super().__init__(model)
        self.bounds = check_bounds(bounds)
        d = self.bounds.shape[-1]
        self.step = check_step(step, d)
        self._cospar = CoSpar(model, num_samples=num_samples, buffer_size=buffer_size)
        if not (isinstance(max_redraws, int) and max_redraws >= 0):
            raise InputDataError(f"max_redraws must be an int >= 0, got {max_redraws!r}")
        self.coordinate_aligned = coordinate_aligned
        self.snap = snap
        self.max_redraws = max_redraws

    @property
    def num_samples(self) -> int:
        """``n``."""
        return self._cospar.num_samples

    @property
    def buffer_size(self) -> int:
        """``b``."""
        return self._cospar.buffer_size

    def incumbent(
        self,
        visited: Tensor,
        visited_mask: Tensor | None = None,
        *,
        generator: prandom.GeneratorLike = None,
    ) -> Tensor:
        """Posterior-mean argmax over the visited actions (`batch x d`).

        Runs with no visited action get a uniformly random point of the box.
        """
        batch = self.model.batch_shape
        d = self.bounds.shape[-1]
        lb, ub = self.bounds
        rand = lb + (ub - lb) * prandom.rand((*batch, d), generator)
        if self.snap:
            rand = snap_to_grid(rand, self.bounds, self.step)
        if visited.shape[-2] == 0:
            return rand
        with torch.no_grad():
            post: Any = self.model.posterior(visited)
            mean = post.mean.squeeze(-1)  # batch x V
        if visited_mask is not None:
            mean = mean.masked_fill(~visited_mask, float("-inf"))
        best = mean.argmax(-1)  # batch
        Xv = visited.expand(*batch, *visited.shape[-2:])
        x_best = Xv.gather(-2, best.view(*batch, 1, 1).expand(*batch, 1, d)).squeeze(-2)
        if visited_mask is not None:
            has = visited_mask.any(-1, keepdim=True)
            x_best = torch.where(has, x_best, rand)
        return x_best

    def __call__(
        self,
        candidates: Tensor,
        *,
        buffer: Tensor | None = None,
        buffer_mask: Tensor | None = None,
        generator: prandom.GeneratorLike = None,
        visited_mask: Tensor | None = None,
    ) -> LineQuery:
        """Build a line through the incumbent and select on ``visited ∪ line``.

        Args:
            candidates: `batch x V x d` (or `V x d`) visited actions (may be empty).
            buffer, buffer_mask: As :class:`CoSpar`.
            generator: Source of randomness (incumbent before data, line, samples).
            visited_mask: `batch x V` bool, False for padding rows.
        """
        generator = check_strategy_call(generator, buffer, buffer_mask, model=self.model)
        d = self.bounds.shape[-1]
        visited = candidates
        if visited.shape[-1] != d:
            raise InputDataError(
                f"visited actions must be `batch x V x {d}`, got {tuple(visited.shape)}"
            )
        if visited.shape[-2] > 0:
            validate_points(visited, "visited")
            valid = (
                visited
                if visited_mask is None
                else visited.expand(*visited_mask.shape, d)[visited_mask]
            )
            check_in_box(valid, self.bounds, "visited actions")
        if buffer is not None:
            self._cospar.check_buffer(buffer, d)
        batch = self.model.batch_shape
        x_best = self.incumbent(visited, visited_mask, generator=generator)
        line, line_mask, _ = random_line_candidates(
            x_best,
            self.bounds,
            self.step,
            coordinate_aligned=self.coordinate_aligned,
            generator=generator,
        )  # batch x L x d
        if self.snap:
            line = snap_to_grid(line, self.bounds, self.step)
        V = visited.expand(*batch, *visited.shape[-2:]).to(line)
        vmask = (
            torch.ones(V.shape[:-1], dtype=torch.bool)
            if visited_mask is None
            else visited_mask.expand(*batch, -1)
        )
        cand = torch.cat([V, line], dim=-2)  # batch x (V + L) x d
        cmask = torch.cat([vmask, line_mask], dim=-1)  # batch x (V + L)
        samples = joint_samples(
            self.model,
            cand,
            self.num_samples + self.max_redraws,
            generator=generator,
            candidate_mask=cmask,
        )
        if self.max_redraws > 0:
            samples = _without_repeats(
                samples, cand, cmask, buffer, buffer_mask, self.num_samples, self.buffer_size
            )
        q = select_argmax(
            samples,
            cand,
            buffer=buffer,
            buffer_mask=buffer_mask,
            buffer_size=self.buffer_size,
            candidate_mask=cmask,
        )
        return LineQuery(
            points=q.points,
            candidate_indices=q.candidate_indices,
            items=q.items,
            pairs=q.pairs,
            pair_mask=q.pair_mask,
            incumbent=x_best,
            line=line,
            line_mask=line_mask,
        )
