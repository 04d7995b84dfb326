r"""The Laplace posterior covariance :math:`K_{**} - V^\top V` as a lazy operator.

``PreferenceGP.posterior(X)`` at `q` points needs :math:`V = L^{-1} \Lambda^{1/2}
\tilde A K(X, X_*)` (`m x q`, one triangular solve) for every posterior
quantity, but the dense `q x q` covariance costs another :math:`m q^2`
multiply-adds and the prior block :math:`K_{**}` another kernel evaluation.
Most callers only want the variance (plots, UCB-type acquisitions) or a
sample. :class:`LaplacePosteriorCovariance` keeps the two factors:

- ``diagonal()`` (hence ``MultivariateNormal.variance``) is
  :math:`\mathrm{diag}\,K_{**} - \sum_k V_{k\cdot}^2` (column norms): `O(m q)`;
- matrix products are :math:`K_{**} r - V^\top (V r)`;
- everything else (``to_dense``, indexing, batch reshapes) materializes the
  exact dense matrix, and root decompositions always use its Cholesky
  factorization instead of switching to Lanczos above ``max_cholesky_size``:
  samples stay exact for any `q`.

Jitter: the dense matrix can be numerically singular where the data allow it
(test points closer than the lengthscales resolve, e.g. lengthscales far
beyond the inputs' spread with no nugget, or repeated test points). Its
Cholesky factor then comes from ``linear_operator``'s ``psd_safe_cholesky``:
a jitter of ``linear_operator.settings.cholesky_jitter`` (1e-8 in float64,
1e-6 in float32) times 1, 10, 100 on the diagonal, each try announced by its
``NumericalWarning`` ("A not p.d., added jitter ..."). If that fails too, or
the matrix has NaN entries, a :class:`~prefopt.exceptions.ModelFittingError`
says so.
"""

from __future__ import annotations

from typing import Any

import torch
from linear_operator import to_linear_operator
from linear_operator.operators import LinearOperator, TriangularLinearOperator
from linear_operator.utils.cholesky import psd_safe_cholesky
from linear_operator.utils.errors import NanError, NotPSDError
from torch import Tensor

from prefopt.data import equal_points
from prefopt.exceptions import ModelFittingError

__all__ = ["LaplacePosteriorCovariance", "column_squares"]


# rows of V squared at a time in column_squares (a slab small enough for the cache)
_SQUARE_ROWS = 64


def column_squares(V: Tensor) -> Tensor:
    r""":math:`\sum_k V_{kj}^2`: `... x m x q` to `... x q`, differentiable (gradient :math:`2V`).

    On the CPU squared slab by slab of rows: ``vecdot`` (and autograd's ``V * V``)
    squares all of ``V`` into a new `m x q` tensor first, whose page faults cost
    more than the squares themselves. Elsewhere (CUDA), one ``vecdot``.
    """
    if V.device.type != "cpu":
        return torch.linalg.vecdot(V, V, dim=-2)
    return _ColumnSquares.apply(V)


class _ColumnSquares(torch.autograd.Function):
    @staticmethod
    def forward(ctx, V):  # type: ignore[override]
        ctx.save_for_backward(V)
        out = V.new_zeros(*V.shape[:-2], V.shape[-1])
        for i in range(0, V.shape[-2], _SQUARE_ROWS):
            slab = V[..., i : i + _SQUARE_ROWS, :]
            out.add_(torch.linalg.vecdot(slab, slab, dim=-2))
        return out

    @staticmethod
    def backward(ctx, grad):  # type: ignore[override]
        (V,) = ctx.saved_tensors
        return 2.0 * V * grad.unsqueeze(-2)


class LaplacePosteriorCovariance(LinearOperator):
    r"""Lazy :math:`K_{**} - V^\top V` (`batch x q x q`).

    Args:
        prior: `batch x q x q` prior covariance at the test points, a tensor or a
            (lazy) linear operator whose ``diagonal()`` is cheap (e.g. a GPyTorch
            kernel evaluated lazily).
        V: `batch x m' x q` whitened cross-covariance (:math:`m'` rows: the
            comparisons that carry curvature, see :func:`~prefopt.models.laplace.posterior_root`).
        X: `batch x q x d` the test points, for the nugget term.
        nugget: :math:`\sigma_n^2` added where two test points are equal.
        prior_diag: `batch x q` the diagonal of ``prior`` where the caller knows it
            (a stationary kernel's outputscale), instead of evaluating it.
    """

    def __init__(
        self,
        prior: LinearOperator | Tensor,
        V: Tensor,
        X: Tensor | None = None,
        nugget: float = 0.0,
        prior_diag: Tensor | None = None,
    ) -> None:
        prior = to_linear_operator(prior)
        if nugget > 0 and X is None:
            raise ValueError("the nugget term needs the test points X")
        args = (prior, V) if X is None else (prior, V, X)
        super().__init__(*args, nugget=nugget, prior_diag=prior_diag)
        self.prior = prior
        self.V = V
        self.X = X
        self.nugget = float(nugget)
        self.prior_diag = prior_diag
        self._nugget_cache: Tensor | None = None

    def _nugget_dense(self) -> Tensor | None:
        r""":math:`\sigma_n^2 \mathbb 1[x_i = x_j]` (`batch x q x q`), built once."""
        if self.nugget <= 0 or self.X is None:
            return None
        if self._nugget_cache is None:
            same = equal_points(self.X, self.X)  # batch x q x q
            self._nugget_cache = self.nugget * same.to(self.V)
        return self._nugget_cache

    # ----------------------------------------------------------- required API
    def _size(self) -> torch.Size:
        q = self.V.shape[-1]
        batch = torch.broadcast_shapes(self.prior.shape[:-2], self.V.shape[:-2])
        return torch.Size((*batch, q, q))

    def _matmul(self, rhs: Tensor) -> Tensor:
        out = self.prior._matmul(rhs) - self.V.mT @ (self.V @ rhs)
        nug = self._nugget_dense()
        return out if nug is None else out + nug @ rhs

    def _transpose_nonbatch(self) -> LaplacePosteriorCovariance:
        return self  # symmetric

    # -------------------------------------------------------------- fast paths
    def _diagonal(self) -> Tensor:
        prior = self.prior._diagonal() if self.prior_diag is None else self.prior_diag
        diag = prior - column_squares(self.V)
        return diag + self.nugget if self.nugget > 0 else diag

    def to_dense(self) -> Tensor:
        dense = self.prior.to_dense() - self.V.mT @ self.V
        nug = self._nugget_dense()
        return dense if nug is None else dense + nug

    def _choose_root_method(self) -> str:
        return "cholesky"

    def _cholesky(self, upper: bool | None = False) -> LinearOperator:
        dense = self.to_dense()
        if dense.shape[-1] == 1:
            return TriangularLinearOperator(dense.clamp_min(0.0).sqrt())
        try:
            factor = psd_safe_cholesky(dense, upper=upper)
        except (NotPSDError, NanError) as err:
            raise ModelFittingError(
                f"the posterior covariance of {dense.shape[-1]} test points (batch "
                f"{tuple(dense.shape[:-2])}) has no Cholesky factor even with jitter: {err}; "
                "use fewer or more distinct test points, or a nugget > 0"
            ) from err
        return TriangularLinearOperator(factor.contiguous(), upper)

    def evaluate_kernel(self) -> LinearOperator:
        return self

    # ---------------------------------------------- everything else: dense, exact
    def _dense_op(self) -> LinearOperator:
        return to_linear_operator(self.to_dense())

    def _getitem(self, row_index: Any, col_index: Any, *batch_indices: Any) -> LinearOperator:
        return self._dense_op()._getitem(row_index, col_index, *batch_indices)

    def _get_indices(self, row_index: Any, col_index: Any, *batch_indices: Any) -> Tensor:
        return self._dense_op()._get_indices(row_index, col_index, *batch_indices)

    def _expand_batch(self, batch_shape: torch.Size | list[int]) -> LinearOperator:
        return self._dense_op()._expand_batch(batch_shape)

    def _permute_batch(self, *dims: int) -> LinearOperator:
        return self._dense_op()._permute_batch(*dims)

    def _unsqueeze_batch(self, dim: int) -> LinearOperator:
        return self._dense_op()._unsqueeze_batch(dim)
