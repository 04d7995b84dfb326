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
