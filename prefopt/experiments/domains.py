r"""The two action domains of the preference loop: a fixed grid and a box."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from torch import Tensor

__all__ = ["BoxDomain", "GridDomain", "Utility"]

Utility = Callable[[Tensor], Tensor]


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
    r"""A box of actions; each run keeps a registry of the distinct actions it visited.

    Attributes:
        bounds: `2 x d` box.
        step: `d` step of the box's action grid (LineCoSpar's line step; with
            ``snap``, every strategy's actions are rounded to it).
        utility: Batched true utility, `R x k x d -> R x k`.
        optimum: `R` true optimal values (for normalization ``v / optimum`` unless
            ``normalize`` is given).
        normalize: Optional map of values `R x k` to normalized values.
        coactive: Optional rule ``(X: R x k x d, generator) -> feedback`` on points.
        coordinate_aligned, max_redraws: Options of the default strategy,
            :class:`~prefopt.acquisition.LineCoSpar` (``max_redraws = 50``:
            POLAR's redraw of repeated actions).
        snap: Round actions to ``lb + k * step`` (LineCoSpar's lines and the
            other strategies' box points).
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
