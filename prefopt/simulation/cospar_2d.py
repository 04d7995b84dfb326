r"""CoSpar's 100 two-dimensional synthetic objectives, their reference results,
and a seeded generator of new draws from the same Gaussian process.

The shipped functions and results come from the public CoSpar repository
(ernovoseller/CoSpar, MIT licence, copyright 2020 ernovoseller; the licence is
``prefopt/simulation/data/LICENSE-CoSpar.txt``), converted from ``.mat`` to
``.npz`` without changing any value.

Indexing follows the reference code: the objective at grid point ``k``
(``points[k] = (x_i, y_j)`` with ``k = 30 i + j``) is
``sample.reshape(100, -1)[:, k]`` and the gradient along coordinate ``d`` is
``gradient[:, d].reshape(100, -1)[:, k]``, with ``gradient =
np.gradient(sample, 1/29, 1/29)`` (central differences inside, one-sided at
the edges).

References: docs/algorithms.md §2.2, §2.3, §7.1; CoSpar (Tucker, Novoseller et
al., "Preference-based learning for exoskeleton gait optimization", ICRA 2020,
arXiv 1909.12316).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from importlib import resources

import numpy as np
import torch
from torch import Tensor

from prefopt.exceptions import InputDataError, ModelFittingError
from prefopt.simulation.objectives import GridObjective

__all__ = [
    "COSPAR_2D_VARIANTS",
    "cospar_2d_grid",
    "grid_gradient",
    "load_cospar_2d_objectives",
    "load_cospar_2d_reference_results",
    "sample_cospar_2d_functions",
]

COSPAR_2D_VARIANTS = (
    "n2_b0",
    "n3_b0",
    "n1_b1",
    "n2_b0_coactive",
    "n3_b0_coactive",
    "n1_b1_coactive",
)
"""The six variants of the CoSpar 2-D study: ``n`` actions per iteration,
buffer ``b``, with or without coactive feedback."""

_DTYPE = torch.float64


@functools.lru_cache(maxsize=2)
def _load_npz(filename: str) -> dict[str, np.ndarray]:
    path = resources.files("prefopt.simulation") / "data" / filename
    with resources.as_file(path) as p, np.load(p) as data:
        arrays = {k: np.array(data[k]) for k in data.files}
    for a in arrays.values():
        a.setflags(write=False)
    return arrays


def cospar_2d_grid(grid_size: int = 30) -> Tensor:
    """The grid ``points[grid_size * i + j] = (x_i, y_j)``, ``x = y = linspace(0, 1)``.

    Returns:
        `grid_size^2 x 2` float64 points.
    """
    x = torch.linspace(0, 1, grid_size, dtype=_DTYPE)
    gx, gy = torch.meshgrid(x, x, indexing="ij")  # grid_size x grid_size
    return torch.stack([gx.reshape(-1), gy.reshape(-1)], dim=-1)  # N x 2


def grid_gradient(values: Tensor, grid_shape: Sequence[int], spacing: float) -> Tensor:
    r"""Gradients of gridded functions by ``np.gradient``'s finite differences.

    Second-order central differences inside, first-order one-sided at the edges
    (``torch.gradient``, bit-identical to ``np.gradient`` with a scalar spacing).

    Args:
        values: `batch_shape x N` values on a row-major grid of shape ``grid_shape``.
        grid_shape: Grid sizes per dimension, product ``N``.
        spacing: The grid step (the same in every dimension).

    Returns:
        `batch_shape x d x N` gradients.
    """
    grid_shape = tuple(grid_shape)
    d = len(grid_shape)
    batch = values.shape[:-1]
    grid = values.reshape(*batch, *grid_shape)  # batch_shape x n_1 x ... x n_d
    dims = tuple(range(len(batch), len(batch) + d))
    grads = torch.gradient(grid, spacing=spacing, dim=dims, edge_order=1)
    return torch.stack(grads, dim=len(batch)).reshape(*batch, d, -1)  # batch x d x N


def load_cospar_2d_objectives() -> GridObjective:
    """The 100 shipped CoSpar 2-D objectives on the 30 x 30 grid.

    Returns:
        A :class:`GridObjective` with ``points`` `900 x 2`, ``values`` `100 x 900`
        (``values[r, k] = sample[r].flatten()[k]``), ``gradients`` `100 x 2 x 900`
        (the shipped ``np.gradient`` arrays) and ``grid_shape = (30, 30)``.
        Run ``r`` of the reference study uses function ``r``.
    """
    data = _load_npz("cospar_2d_objectives.npz")
    n = data["sample"].shape[0]
    values = torch.tensor(data["sample"].reshape(n, -1), dtype=_DTYPE)  # 100 x 900
    gradients = torch.tensor(data["gradient"].reshape(n, 2, -1), dtype=_DTYPE)
    points = torch.tensor(data["points_to_sample"], dtype=_DTYPE)  # 900 x 2
    return GridObjective(
        points, values, gradients=gradients, grid_shape=(30, 30), name="cospar_2d"
    )


def load_cospar_2d_reference_results() -> dict[str, Tensor]:
    """The reference CoSpar code's results on the shipped functions.

    Returns:
        A dict from each name in :data:`COSPAR_2D_VARIANTS` to a `100 x 150`
        float64 tensor: the raw objective value of the action executed at each
        trial of run ``r`` (on function ``r``). Normalize it with
        ``load_cospar_2d_objectives().normalize(values)``.
    """
    data = _load_npz("cospar_2d_reference_results.npz")
    return {k: torch.tensor(data[k], dtype=_DTYPE) for k in COSPAR_2D_VARIANTS}


def sample_cospar_2d_functions(
    num_functions: int,
    *,
    generator: torch.Generator | None = None,
    grid_size: int = 30,
    mean: float = 0.5,
    outputscale: float = 0.1,
    lengthscale: float = 0.15,
    jitter: float = 1e-8,
) -> GridObjective:
    r"""New draws from the GP that generated the CoSpar 2-D functions (§7.1).

    Constant mean ``mean`` and kernel :math:`s \exp(-\tfrac12 \|\Delta x /
    \ell\|^2) + \text{jitter}\,\delta` on :func:`cospar_2d_grid`; gradients by
    :func:`grid_gradient` with spacing ``1 / (grid_size - 1)``, so that the
    reference coactive rule applies unchanged.

    Args:
        num_functions: How many functions to draw.
        generator: The random generator.
        grid_size: Points per dimension.
        mean: The GP's constant mean.
        outputscale: The kernel variance ``s``.
        lengthscale: The kernel lengthscale :math:`\ell`.
        jitter: Diagonal jitter for the Cholesky factor.

    Returns:
        A batched :class:`GridObjective` (``batch_shape = (num_functions,)``).

    Raises:
        InputDataError: On ``num_functions < 1``, ``grid_size < 2``, or a
            non-positive outputscale, lengthscale or jitter.
    """
    if num_functions < 1 or grid_size < 2:
        raise InputDataError(
            f"need num_functions >= 1 and grid_size >= 2, got {num_functions}, "
            f"{grid_size}"
        )
    for name, value in (("outputscale", outputscale), ("lengthscale", lengthscale)):
        if not (math.isfinite(value) and value > 0):
            raise InputDataError(f"{name} must be positive and finite, got {value!r}")
    if not (math.isfinite(jitter) and jitter >= 0):
        raise InputDataError(f"jitter must be finite and >= 0, got {jitter!r}")
    points = cospar_2d_grid(grid_size)  # N x 2
    sq = torch.cdist(points, points).square() / lengthscale**2  # N x N
    K = outputscale * torch.exp(-0.5 * sq)
    K.diagonal().add_(jitter)
    L, info = torch.linalg.cholesky_ex(K)
    if int(info) != 0:
        raise ModelFittingError(
            f"Cholesky of the GP kernel failed; raise jitter={jitter}"
        )
    z = torch.randn(num_functions, points.shape[0], dtype=_DTYPE, generator=generator)
    values = mean + z @ L.T  # num_functions x N
    gradients = grid_gradient(values, (grid_size, grid_size), 1.0 / (grid_size - 1))
    return GridObjective(
        points,
        values,
        gradients=gradients,
        grid_shape=(grid_size, grid_size),
        name="cospar_2d_sampled",
    )
