r"""Candidate sets: grids, and random lines through the incumbent (LineCoSpar).

A LineCoSpar line [Tucker2020linecospar]_ through ``anchor`` with direction ``u``
(a random unit vector, or a random coordinate axis) and per-dimension step
``delta`` is :math:`\{a + k\,(\delta \odot u) : k \in \mathbb{Z}\} \cap [lb, ub]`,
walking outwards until the first point leaves the box; the anchor itself
(``k = 0``) is on the line (POLAR / thesis semantics). Lines of different runs
have different lengths, so they are padded and come with a mask.

.. [Tucker2020linecospar] M. Tucker, M. Cheng, E. Novoseller, et al.
   Human preference-based learning for high-dimensional optimization of
   exoskeleton walking gaits. IROS 2020.
"""

from __future__ import annotations

import torch
from torch import Tensor

from prefopt import random as prandom
from prefopt.data import check_step
from prefopt.exceptions import InputDataError

__all__ = ["check_bounds", "grid_candidates", "random_line_candidates", "snap_to_grid"]


def check_bounds(bounds: Tensor, dim: int | None = None) -> Tensor:
    """Validate `2 x d` box bounds (finite, lower < upper)."""
    if not isinstance(bounds, Tensor) or bounds.dim() != 2 or bounds.shape[0] != 2:
        shape = tuple(bounds.shape) if isinstance(bounds, Tensor) else type(bounds).__name__
        raise InputDataError(f"bounds must be a `2 x d` tensor, got {shape}")
    if dim is not None and bounds.shape[-1] != dim:
        raise InputDataError(f"bounds must be `2 x {dim}`, got {tuple(bounds.shape)}")
    if not torch.isfinite(bounds).all() or not (bounds[0] < bounds[1]).all():
        raise InputDataError("bounds must be finite with lower < upper in every dimension")
    return bounds.to(torch.float64)


def check_in_box(X: Tensor, bounds: Tensor, name: str) -> None:
    """Raise unless the `... x d` points are finite and inside the box (to 1e-9 of its span)."""
    if X.numel() == 0:
        return
    if not torch.isfinite(X).all():
        raise InputDataError(f"{name} must be finite (got NaN or inf)")
    tol = 1e-9 * (bounds[1] - bounds[0])
    outside = (bounds[0] - tol > X) | (bounds[1] + tol < X)
    if bool(outside.any()):
        raise InputDataError(
            f"{name} must lie inside the box bounds; {int(outside.any(-1).sum())} point(s) do not"
        )


def grid_candidates(bounds: Tensor, num_per_dim: int | list[int]) -> Tensor:
    """A full grid over the box: `prod(num_per_dim) x d`, last dimension fastest.

    For ``d = 2`` and 30 points per dimension, row ``30 i + j`` is ``(x_i, y_j)``,
    the CoSpar reference ordering.
    """
    bounds = check_bounds(bounds)
    d = bounds.shape[-1]
    counts = [num_per_dim] * d if isinstance(num_per_dim, int) else list(num_per_dim)
    if len(counts) != d or min(counts) < 1:
        raise InputDataError(f"num_per_dim must give d = {d} counts >= 1, got {num_per_dim}")
    axes = [
        torch.linspace(float(bounds[0, j]), float(bounds[1, j]), c, dtype=torch.float64)
        for j, c in enumerate(counts)
    ]
    return torch.stack(torch.meshgrid(*axes, indexing="ij"), dim=-1).reshape(-1, d)


def snap_to_grid(X: Tensor, bounds: Tensor, step: Tensor) -> Tensor:
    """Round each coordinate to ``lb + k * step`` and clip to the box (`... x d`)."""
    k = torch.round((X - bounds[0]) / step)
    return torch.minimum(torch.maximum(bounds[0] + k * step, bounds[0]), bounds[1])


def random_line_candidates(
    anchor: Tensor,
    bounds: Tensor,
    step: Tensor,
    *,
    coordinate_aligned: bool = False,
    max_steps: int = 200,
    generator: prandom.GeneratorLike = None,
) -> tuple[Tensor, Tensor, Tensor]:
    r"""A random discretized line through each anchor, inside the box.

    Args:
        anchor: `batch x d` points inside the box (the incumbents).
        bounds: `2 x d` box.
        step: `d` positive per-dimension steps :math:`\delta`.
        coordinate_aligned: Use a random coordinate axis instead of a random
            direction (POLAR's ``isCoordinateAligned``).
        max_steps: Cap on the number of steps on each side of the anchor.
        generator: Source of the random directions.

    Returns:
        ``(points, mask, direction)``: `batch x L x d` line points (masked ones
        equal the anchor), `batch x L` bool mask, `batch x d` unit directions.
        The anchor is row ``L // 2``.
    """
    bounds = check_bounds(bounds, anchor.shape[-1])
    step = check_step(step, anchor.shape[-1])
    check_in_box(anchor, bounds, "anchor")
    batch, d = anchor.shape[:-1], anchor.shape[-1]
    if coordinate_aligned:
        axis = prandom.randint(0, d, batch, generator)
        u = torch.nn.functional.one_hot(axis, d).to(torch.float64)
    else:
        u = prandom.randn((*batch, d), generator)
        u = u / u.norm(dim=-1, keepdim=True).clamp_min(1e-300)
    v = step * u  # batch x d, displacement per step
    lo, hi = bounds[0] - anchor, bounds[1] - anchor  # batch x d
    safe = v.abs() > 1e-15
    vs = torch.where(safe, v, torch.ones_like(v))
    a, b = lo / vs, hi / vs
    k_lo = torch.where(safe, torch.minimum(a, b), torch.full_like(v, -float("inf"))).amax(-1)
    k_hi = torch.where(safe, torch.maximum(a, b), torch.full_like(v, float("inf"))).amin(-1)
    k_min = torch.ceil(k_lo - 1e-9).clamp(-max_steps, 0)  # batch
    k_max = torch.floor(k_hi + 1e-9).clamp(0, max_steps)  # batch
    K = int(torch.maximum(-k_min, k_max).max()) if anchor.numel() else 0
    k = torch.arange(-K, K + 1, dtype=torch.float64)  # L
    mask = (k >= k_min.unsqueeze(-1)) & (k <= k_max.unsqueeze(-1))  # batch x L
    points = anchor.unsqueeze(-2) + k.unsqueeze(-1) * v.unsqueeze(-2)  # batch x L x d
    points = torch.minimum(torch.maximum(points, bounds[0]), bounds[1])
    points = torch.where(mask.unsqueeze(-1), points, anchor.unsqueeze(-2).expand_as(points))
    return points, mask, u
