r"""Kernels that GPyTorch does not provide.

:class:`KroneckerDeltaKernel` is the :math:`\ell \to 0` limit of an RBF kernel,
:math:`k(x, x') = \mathbb 1[x = x']`: every distinct point is an independent
utility. The DPS credit models use it over state-action features
(``docs/algorithms.md`` §5.3: "lengthscale 0"), where it turns a preference GP into
Bayesian logistic regression on one weight per feature vector.
"""

from __future__ import annotations

from typing import Any

from gpytorch.kernels import Kernel
from torch import Tensor

from prefopt.data import equal_points

__all__ = ["KroneckerDeltaKernel"]


class KroneckerDeltaKernel(Kernel):
    r""":math:`k(x, x') = 1` where the points are equal (all coordinates), else 0.

    No hyperparameters; wrap it in a ``ScaleKernel`` for a variance. Points
    compare exactly, as the nugget of :class:`~prefopt.models.PreferenceGP`.

    Example:
        >>> from gpytorch.kernels import ScaleKernel
        >>> kernel = ScaleKernel(KroneckerDeltaKernel())
    """

    has_lengthscale = False

    def forward(  # type: ignore[override]
        self, x1: Tensor, x2: Tensor, diag: bool = False, **params: Any
    ) -> Tensor:
        """`batch x n1 x n2` (or `batch x n` with ``diag``) of 0/1 in ``x1``'s dtype."""
        if params.get("last_dim_is_batch", False):
            x1, x2 = x1.mT.unsqueeze(-1), x2.mT.unsqueeze(-1)
        if diag:
            return (x1 == x2).all(-1).to(x1.dtype)
        return equal_points(x1, x2).to(x1.dtype)
