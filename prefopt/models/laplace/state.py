r"""The Laplace state at the mode and the factorization of :math:`B = I + S M S`.

Shared by the solver (:mod:`.solver`), the evidence (:mod:`.evidence`) and the
predictions (:mod:`.predict`, :mod:`.whitening`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
from torch import Tensor

from prefopt.exceptions import ModelFittingError
from prefopt.models.likelihoods import ComparisonLikelihood

__all__ = ["LaplaceState", "WhiteningCount", "chol_inverse", "chol_solve"]


@dataclass
class LaplaceState:
    r"""The Laplace approximation at the mode, in the dual variable.

    Attributes:
        beta: `batch x m` dual mode, :math:`\hat f = K \tilde A^\top \beta`.
        z: `batch x m` standardized differences :math:`M \beta` at the mode.
        sqrt_lam: `batch x m` :math:`\sqrt{w \odot -(\log g)''(z)}`.
        chol: `batch x m x m` lower Cholesky factor of :math:`B`.
        num_iter: Newton iterations taken.
        converged: Whether the tolerance was met for every batch element.
        gram: `batch x m x m` the (detached) ``M`` the mode was found for; with
            ``sqrt_lam`` and ``chol`` it lets the next solve for nearby
            hyperparameters start with cheap chord steps (see :func:`find_mode`).
        dual_cov: `batch x m x m` :math:`S B^{-1} S`, filled in by the evidence's
            backward pass (which computes :math:`B^{-1}` anyway); it turns each
            chord step into two matrix-vector products.
        restricted: ``(rows, U)``: the upper factor restricted to the comparisons
            ``rows`` (:func:`curved_rows`), filled in by the first posterior that
            leaves rows out (:func:`whiten`) and reused by the next ones.
        inverses: One :class:`WhiteningCount` per factor whitened with (the whole
            one, rows ``None``, and the restricted one): the columns whitened so
            far, and the factor's inverse once :func:`whiten` has formed it (after
            :data:`INVERSE_AFTER` times `m'` columns, for a detached mode).
    """

    beta: Tensor
    z: Tensor
    sqrt_lam: Tensor
    chol: Tensor
    num_iter: int = 0
    converged: bool = True
    gram: Tensor | None = None
    dual_cov: Tensor | None = None
    restricted: tuple[Tensor, Tensor] | None = None
    inverses: list[WhiteningCount] = field(default_factory=list)


@dataclass
class WhiteningCount:
    """The columns whitened with one factor of a state, and that factor's inverse.

    Attributes:
        rows: The comparisons the factor is restricted to (``None``: all).
        columns: The right-hand-side columns whitened with it so far.
        inverse: `m' x m'` its inverse (upper triangle; :func:`whiten`), or ``None``.
    """

    rows: Tensor | None
    columns: int = 0
    inverse: Tensor | None = None


def _safe_sqrt(x: Tensor) -> Tensor:
    """sqrt with a finite gradient at 0 (weight-0 rows)."""
    return torch.where(x > 0, x.clamp_min(1e-300).sqrt(), torch.zeros_like(x))


# The solvers' loops run a few dozen small tensor ops per step; for m in the
# hundreds each op's dispatch costs more than its arithmetic. The helpers below
# keep the hot loops short: the tests of one problem (unbatched, or a batch of
# one) are done on Python floats.


def _mv(M: Tensor, v: Tensor) -> Tensor:
    """``M v``: `batch x k x m` times `batch x m` (a plain matrix-vector product unbatched).

    One batch dim of equal size goes straight to ``bmm`` (``matmul`` would add four
    reshaping ops around it).
    """
    if M.dim() == 2 and v.dim() == 1:
        return M @ v
    if M.dim() == 3 and v.dim() == 2 and M.shape[0] == v.shape[0]:
        return torch.bmm(M, v.unsqueeze(-1)).squeeze(-1)
    return (M @ v.unsqueeze(-1)).squeeze(-1)


def _psi(beta: Tensor, z: Tensor, weights: Tensor, log_g: Tensor) -> Tensor:
    r""":math:`\Psi = \sum_k w_k \log g(z_k) - \tfrac12 \beta^\top z` (`batch`)."""
    return torch.linalg.vecdot(weights, log_g) - 0.5 * torch.linalg.vecdot(beta, z)


def _max_abs(x: Tensor) -> Tensor:
    """``max |x|`` over the last dim (`batch`), in one op."""
    return torch.linalg.vector_norm(x, math.inf, -1)


def _form_B(M: Tensor, sqrt_lam: Tensor) -> Tensor:
    """``I + S M S`` (``S = diag(sqrt_lam)``), a new row-major `batch x m x m` tensor."""
    B = (M * sqrt_lam.unsqueeze(-1)).mul_(sqrt_lam.unsqueeze(-2))
    B.diagonal(dim1=-2, dim2=-1).add_(1.0)
    return B


def _cholesky_B(M: Tensor, sqrt_lam: Tensor) -> Tensor:
    """Lower Cholesky of ``I + S M S`` (``S = diag(sqrt_lam)``), with a jitter fallback."""
    B = _form_B(M, sqrt_lam)
    # The upper factor in LAPACK's (column-major) layout is the cheaper one to
    # compute; its transpose, returned, is the lower factor as a row-major view,
    # and ``L.mT`` with ``upper=True`` hands the solvers their native layout
    # (:func:`chol_solve`, :func:`chol_inverse`).
    if not (torch.is_grad_enabled() and B.requires_grad):
        # factored in B's own memory: B is symmetric, so B.mT is B in LAPACK's layout,
        # and the factor needs no m x m buffer of its own, nor a copy into it
        info = torch.empty(B.shape[:-2], dtype=torch.int32, device=B.device)
        U, info = torch.linalg.cholesky_ex(B.mT, upper=True, out=(B.mT, info))
        if int(info.max()) == 0:
            return U.mT
        B = _form_B(M, sqrt_lam)  # overwritten by the failed factorization
    U, info = torch.linalg.cholesky_ex(B, upper=True)
    jitter = 1e-10
    while int(info.max()) > 0:
        if jitter > 1e-4 or not torch.isfinite(B).all():
            raise ModelFittingError(
                "Cholesky of I + Lam^1/2 M Lam^1/2 failed (M is not positive "
                "semi-definite or not finite); check the kernel and the data"
            )
        eye = torch.eye(B.shape[-1], dtype=B.dtype, device=B.device)
        U, info = torch.linalg.cholesky_ex(B + jitter * eye, upper=True)
        jitter *= 10.0
    return U.mT


# A float32 factor gives Newton directions to a relative error of about
# kappa(B) * eps32, and kappa(B) <= trace(B) because B's eigenvalues are >= 1:
# it is used only while that bound stays below this.
_LOW_PRECISION_ERROR = 1e-3


def _cholesky_B_low(M: Tensor, sqrt_lam: Tensor) -> Tensor | None:
    r"""A float32 lower factor of ``I + S M S`` for Newton directions, or ``None``.

    It costs about half a float64 factorization. The solver still tests every
    iterate in float64 (ascent, stationarity), so the mode found is the same to the
    tolerance; only the direction of a step is approximate, by at most
    ``_LOW_PRECISION_ERROR`` relative. ``None`` where that bound does not hold or
    the float32 factorization fails.
    """
    B = _form_B(M.to(torch.float32), sqrt_lam.to(torch.float32))
    bound = B.diagonal(dim1=-2, dim2=-1).sum(-1).max()
    if not float(bound) * torch.finfo(torch.float32).eps <= _LOW_PRECISION_ERROR:
        return None
    info = torch.empty(B.shape[:-2], dtype=torch.int32, device=B.device)
    U, info = torch.linalg.cholesky_ex(B.mT, upper=True, out=(B.mT, info))
    return U.mT if int(info.max()) == 0 else None


def chol_solve(rhs: Tensor, L: Tensor) -> Tensor:
    """``B^-1 rhs`` from the lower factor ``L`` of :class:`LaplaceState` (`... x m x k`).

    Equal to ``torch.cholesky_solve(rhs, L)``, without the copy of ``L`` that the
    state's row-major layout would cost there.
    A float32 factor (:func:`_cholesky_B_low`) solves in float32 and returns ``rhs``'s
    dtype.
    """
    if L.dtype != rhs.dtype:
        return torch.cholesky_solve(rhs.to(L.dtype), L.mT, upper=True).to(rhs.dtype)
    return torch.cholesky_solve(rhs, L.mT, upper=True)


def chol_inverse(L: Tensor) -> Tensor:
    """``B^-1`` (`batch x m x m`) from the lower factor ``L``."""
    return torch.cholesky_inverse(L.mT, upper=True)


def _objective(
    M: Tensor, beta: Tensor, likelihood: ComparisonLikelihood, weights: Tensor
) -> tuple[Tensor, Tensor]:
    """``(Psi(beta), z)`` with ``z = M beta``; both batched."""
    z = _mv(M, beta)  # batch x m
    return _psi(beta, z, weights, likelihood.link_terms(z)[0]), z
