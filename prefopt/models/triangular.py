r"""Products with the inverse of a triangular factor through scipy's BLAS, on one CPU thread.

A model asked for its posterior many times (an acquisition optimized over
thousands of candidates, a plot, repeated benchmarks) whitens every batch of
test points with the same upper Cholesky factor :math:`U` of
:math:`B = U^\top U`: :math:`V = U^{-\top} R`. A triangular solve with `q`
right-hand sides costs :math:`m^2 q` flops, and so does a triangular matrix
product with :math:`W = U^{-1}` formed once (LAPACK ``trtri``, :math:`m^3 / 3`
flops). On one thread the product (OpenBLAS's ``trmm``, shipped with scipy) runs
near matrix-product speed, and the solve (MKL's ``trsm`` in torch, or
OpenBLAS's) does not (``benchmarks/`` and the README give the figures). With
more than one thread torch's
solve parallelizes better, and a second BLAS thread pool beside torch's competes
for the same cores, so the path is taken only where torch runs on one thread
(``OMP_NUM_THREADS=1`` or ``torch.set_num_threads(1)``, the setting for parallel
studies and for timings), and OpenBLAS is then held to one thread as well.

Accuracy: :math:`B` has eigenvalues :math:`\ge 1`, so :math:`\|W\|_2 \le 1`. A
product with a computed inverse is not backward stable as the solve is: its error
is :math:`O(m \epsilon\, \kappa(U) \|W\| \|R\|)` with
:math:`\kappa(U) = \kappa(B)^{1/2}`, up to :math:`\kappa(U)` times the solve's
relative to :math:`\|V\|`. In practice the two agree to rounding: on the tests'
factors (m = 300) at :math:`\kappa(B) = 7.8 \cdot 10^5` the product's largest error
is :math:`5 \cdot 10^{-15}` of :math:`\max |V|` (the solve's :math:`4 \cdot
10^{-15}`, against a refined solution), at :math:`7 \cdot 10^7` it is
:math:`2 \cdot 10^{-14}` (the solve's :math:`7 \cdot 10^{-15}`).

The factor never needs a gradient on this path (it is the model's cached,
detached mode); gradients flow to the right-hand side (:class:`WhitenProduct`).
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from typing import Any

import numpy as np
import torch
from scipy.linalg import blas, lapack
from torch import Tensor

from prefopt.exceptions import ModelFittingError

__all__ = ["WhitenProduct", "inverse_applicable", "upper_inverse", "whiten_by_inverse_"]

# the product is taken for factors of at least MIN_ROWS rows and calls of at least
# MIN_COLUMNS columns: below either, OpenBLAS's call overhead (numpy views and the
# thread limit) is not repaid (the measured crossover is in the README)
MIN_ROWS = 128
MIN_COLUMNS = 64

_BLAS: Any = None  # threadpoolctl's controller of the loaded BLAS libraries, made once


@contextlib.contextmanager
def _one_blas_thread() -> Iterator[None]:
    """Holds scipy's BLAS (OpenBLAS) to one thread."""
    global _BLAS
    if _BLAS is None:
        from threadpoolctl import ThreadpoolController

        _BLAS = ThreadpoolController().select(user_api="blas")
    with _BLAS.limit(limits=1):
        yield


def inverse_applicable(upper: Tensor, columns: int) -> bool:
    """Whether :func:`whiten_by_inverse_` serves ``upper`` for ``columns`` right-hand
    sides: `m x m` (no batch), ``m >=`` :data:`MIN_ROWS`, ``columns >=``
    :data:`MIN_COLUMNS`, float32/float64 on the CPU, no gradient, torch on one thread."""
    return (
        upper.dim() == 2
        and upper.shape[-1] >= MIN_ROWS
        and columns >= MIN_COLUMNS
        and upper.device.type == "cpu"
        and upper.dtype in (torch.float32, torch.float64)
        and not upper.requires_grad
        and torch.get_num_threads() == 1
    )


def upper_inverse(upper: Tensor) -> Tensor:
    r""":math:`W = U^{-1}` of an `m x m` upper triangular ``upper`` (LAPACK ``trtri``).

    Only the upper triangle of the result is meaningful (the products below read
    no other entry).

    Raises:
        ModelFittingError: For a singular factor (a Cholesky factor of :math:`B`,
            whose eigenvalues are at least 1, never is).
    """
    u = upper.detach().numpy()
    trtri = lapack.get_lapack_funcs("trtri", (u,))
    with _one_blas_thread():
        W, info = trtri(u, lower=0)
    if info != 0:
        raise ModelFittingError(
            f"the posterior's triangular factor is singular (LAPACK trtri info = {info})"
        )
    return torch.from_numpy(W)


def _trmm_rows_(out: Tensor, W: Tensor, *, transpose: bool) -> None:
    """``out := op(W) out`` in place, ``op`` = transpose or identity; ``out`` contiguous."""
    o = out.detach().numpy()  # (the caller handles autograd)
    trmm = blas.get_blas_funcs("trmm", (o,))
    # out (C order) is out^T in Fortran order: out^T op(W)^T = (op(W) out)^T in place
    with _one_blas_thread():
        res = trmm(
            1.0, W.numpy(), o.T, side=1, lower=0, trans_a=0 if transpose else 1, overwrite_b=1
        )
    if not np.shares_memory(res, o):  # (f2py copied: put the product where it belongs)
        out.copy_(torch.from_numpy(res.T))


def whiten_by_inverse_(rhs: Tensor, W: Tensor) -> Tensor:
    r""":math:`V = W^\top R = U^{-\top} R` in the memory of ``rhs``.

    Args:
        rhs: `m x q` contiguous, overwritten (no gradient through this call; see
            :class:`WhitenProduct`).
        W: `m x m` :func:`upper_inverse` of the factor.

    Returns:
        ``rhs``, now holding :math:`V`.
    """
    _trmm_rows_(rhs, W, transpose=True)
    # (written through numpy: tell autograd, so that a use of the old values fails)
    torch.autograd.graph.increment_version(rhs)
    return rhs


class WhitenProduct(torch.autograd.Function):
    r""":math:`V = W^\top R` in the memory of ``R`` (a temporary), differentiable in ``R``.

    The factor is constant on this path, so the backward pass is :math:`\bar R = W \bar V`
    (a torch product, itself differentiable, where the backward pass builds a graph).
    """

    @staticmethod
    def forward(ctx, rhs, W):  # type: ignore[override]
        whiten_by_inverse_(rhs, W)
        ctx.mark_dirty(rhs)
        ctx.save_for_backward(W)
        return rhs

    @staticmethod
    def backward(ctx, grad):  # type: ignore[override]
        (W,) = ctx.saved_tensors
        if torch.is_grad_enabled():  # (create_graph: a differentiable product)
            return W.triu() @ grad, None
        H = grad.clone(memory_format=torch.contiguous_format)
        _trmm_rows_(H, W, transpose=False)
        return H, None
