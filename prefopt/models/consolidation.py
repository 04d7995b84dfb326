r"""Merging near-duplicate datapoints, as BoTorch's ``PairwiseGP`` does.

Two datapoints within ``atol + rtol * |x|`` of each other (every coordinate)
are one item: comparisons that named either now name the one kept, and a
comparison between the two (an item against itself) carries no information
about the utility and gets weight 0. Only unbatched data is consolidated
(in a batch the merged sets would differ in size between members), as in
``PairwiseGP``.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from botorch.models.utils.assorted import consolidate_duplicates
from torch import Tensor

__all__ = ["Consolidated", "consolidate"]


@dataclass(frozen=True)
class Consolidated:
    """Datapoints and comparisons after merging duplicates.

    Attributes:
        datapoints: `n' x d` the points kept (first of each group, in order).
        comparisons: `m x 2` the comparisons, re-indexed into ``datapoints``.
        weights: `m` the weights, 0 where a comparison became a self-comparison.
        indices: `n` the row of ``datapoints`` each original point became.
    """

    datapoints: Tensor
    comparisons: Tensor
    weights: Tensor
    indices: Tensor


def _any_close(X: Tensor, rtol: float, atol: float) -> bool:
    r"""Whether two rows of ``X`` (`n x d`) might be duplicates within the tolerances.

    Conservative (a ``True`` is then decided exactly by BoTorch's
    ``consolidate_duplicates``): looks for two rows within
    :math:`b = atol + rtol \max|X|` of each other in every coordinate. With the
    rows sorted by their first coordinate, such a pair ``k`` places apart has
    every pair between it within ``b`` in that coordinate too, so offsets
    ``k = 1, 2, ...`` are compared (one vectorized difference each) until no
    pair ``k`` apart is within ``b`` in the first coordinate: a few offsets for
    scattered points, one per point of a grid line on a grid.
    """
    bound = atol + rtol * float(X.abs().max())
    S = X[X[:, 0].argsort()]  # n x d, sorted by the first coordinate
    for k in range(1, S.shape[-2]):
        window = (S[k:, 0] - S[:-k, 0]) <= bound  # n - k
        if not bool(window.any()):
            return False
        close = (S[k:] - S[:-k]).abs().amax(-1) <= bound  # n - k
        if bool((close & window).any()):
            return True
    return False


def consolidate(
    datapoints: Tensor, comparisons: Tensor, weights: Tensor, rtol: float, atol: float
) -> Consolidated | None:
    """Merge datapoints closer than the tolerances (``botorch``'s ``consolidate_duplicates``).

    Args:
        datapoints: `n x d` points (unbatched).
        comparisons: `m x 2` long comparisons.
        weights: `m` comparison weights.
        rtol: Relative tolerance.
        atol: Absolute tolerance.

    Returns:
        The merged data, or ``None`` when no two points are duplicates.
    """
    if datapoints.dim() != 2 or datapoints.shape[-2] < 2:
        return None
    if not _any_close(datapoints, rtol, atol):
        return None  # the usual case, decided without BoTorch's per-pair Python loop
    X, comps, indices = consolidate_duplicates(datapoints, comparisons, rtol=rtol, atol=atol)
    if X.shape[-2] == datapoints.shape[-2]:
        return None
    comps = comps.reshape(-1, 2).to(comparisons.device)  # m x 2 (also for m = 0)
    weights = torch.where(comps[:, 0] == comps[:, 1], torch.zeros_like(weights), weights)
    return Consolidated(X, comps, weights, indices)
