r"""Whitening with the mode's factor: :math:`L^{-1}` times right-hand sides.

A triangular solve, or for a model asked for many posteriors a product with the
factor's inverse once that has paid for itself (:mod:`prefopt.models.triangular`).
"""

from __future__ import annotations

import torch
from torch import Tensor

from prefopt.models import triangular
from prefopt.models.laplace.state import LaplaceState, WhiteningCount

__all__ = ["INVERSE_AFTER", "whiten"]


def _restricted_upper(state: LaplaceState, rows: Tensor) -> Tensor:
    """The upper factor on ``rows``, cached on ``state`` where no gradient flows."""
    cached = state.restricted
    if cached is not None and _same_rows(cached[0], rows):
        return cached[1]
    upper = state.chol.mT.index_select(-2, rows).index_select(-1, rows)
    if not upper.requires_grad:  # (a detached mode: the model's cached state)
        state.restricted = (rows, upper)
    return upper


# a detached mode whose posteriors have whitened this many times m columns gets
# its factor's inverse (triangular). At m = 1000 on one thread the trtri takes
# 12.7 ms and each later 1000 columns 5.5 ms less (19.9 against 25.4 ms), so the
# inverse pays for itself after about 2.3 m columns; formed after 2 m, it costs at
# most about as much as the solves before it where no more follow (rent or buy)
INVERSE_AFTER = 2


def _same_rows(a: Tensor | None, b: Tensor | None) -> bool:
    if a is None or b is None:
        return a is b
    return a.shape == b.shape and torch.equal(a, b)


def _cached_inverse(
    state: LaplaceState, upper: Tensor, rows: Tensor | None, rhs: Tensor
) -> Tensor | None:
    """``upper``'s inverse where :mod:`~prefopt.models.triangular` serves it, or ``None``.

    Formed once ``upper`` has whitened :data:`INVERSE_AFTER` times `m'` columns
    in calls the product serves (counting this call's, ``rhs``'s; see
    :func:`~prefopt.models.triangular.inverse_applicable`), then kept on
    ``state``: one count per factor (all rows, the curved rows), so that calls
    alternating between them form each inverse once.
    """
    if not (
        triangular.inverse_applicable(upper, rhs.shape[-1])
        and rhs.dtype == upper.dtype
        and rhs.device == upper.device
    ):
        return None
    count = next((c for c in state.inverses if _same_rows(c.rows, rows)), None)
    if count is None:
        count = WhiteningCount(rows)
        state.inverses = [*state.inverses[-1:], count]  # (at most two factors per state)
    if count.inverse is None:
        count.columns += rhs.shape[-1]
        if count.columns >= INVERSE_AFTER * upper.shape[-1]:
            count.inverse = triangular.upper_inverse(upper)
    return count.inverse


def whiten(
    state: LaplaceState, rhs: Tensor, rows: Tensor | None = None, *, overwrite_rhs: bool = False
) -> Tensor:
    r""":math:`V = L^{-1} \cdot` ``rhs``, with the factor restricted to ``rows``.

    A triangular solve; for a model asked for many posteriors, on one CPU thread,
    a product with the factor's inverse once that has paid for itself
    (:func:`_cached_inverse`, :mod:`~prefopt.models.triangular`).

    Args:
        state: The mode.
        rhs: `... x batch x m' x q` right-hand sides :math:`\Lambda^{1/2} \tilde A
            K(X, X_*)` on the rows ``rows`` (all ``m`` if ``None``; see
            :func:`curved_rows`). Leading t-batches share the factor and are
            folded into the columns of one triangular solve.
        overwrite_rhs: ``rhs`` is a temporary of the caller's: solve in its memory
            (no `m' x q` output buffer to allocate and fill; for a 1000 x 1000
            solve 1-4 ms of page faults and copying), under autograd through
            :class:`_WhitenInPlace` or
            :class:`~prefopt.models.triangular.WhitenProduct` (a leaf tensor that
            needs a gradient, or a view, is solved out of place, or copied first).

    Returns:
        `... x batch x m' x q` (``rhs`` itself, or a view of its memory, where
        solved in place).
    """
    upper = state.chol.mT  # B = U^T U in LAPACK's layout
    if rows is not None:
        upper = _restricted_upper(state, rows)
    extra = rhs.dim() - upper.dim()
    if extra > 0 and rhs.shape[extra:-2] == upper.shape[:-2]:
        # t-batches (e.g. EUBO's candidate pairs) share the factor: fold them into
        # the right-hand side's columns instead of broadcasting the factor
        t_shape, q = rhs.shape[:extra], rhs.shape[-1]
        folded = rhs.movedim(tuple(range(extra)), tuple(range(-extra - 1, -1)))
        folded = folded.reshape(*upper.shape[:-1], -1)  # batch x m' x (t q)
        inverse = _cached_inverse(state, upper, rows, folded)
        if inverse is None:
            V = torch.linalg.solve_triangular(upper.mT, folded, upper=False)
        else:  # in folded's memory: a copy of rhs's, unless rhs was laid out so already
            if not folded.is_contiguous() or (
                folded.data_ptr() == rhs.data_ptr() and not overwrite_rhs
            ):
                folded = folded.clone(memory_format=torch.contiguous_format)
            V = _in_place(upper, folded, inverse)
            assert V is not None  # (with an inverse at hand, always in place)
        V = V.reshape(*upper.shape[:-1], *t_shape, q)  # batch x m' x t x q
        return V.movedim(tuple(range(-extra - 1, -1)), tuple(range(extra)))  # t x b x m' x q
    # solved as V^T U = rhs^T: LAPACK's layout, no transposed copies of U or rhs
    if overwrite_rhs and rhs.is_contiguous() and rhs.shape[:-2] == upper.shape[:-2]:
        inverse = _cached_inverse(state, upper, rows, rhs)
        V = _in_place(upper, rhs, inverse)
        if V is not None:
            return V
    return torch.linalg.solve_triangular(upper, rhs.mT, upper=True, left=False).mT


def _in_place(upper: Tensor, rhs: Tensor, inverse: Tensor | None) -> Tensor | None:
    r""":math:`U^{-\top}` ``rhs`` in ``rhs``'s memory (contiguous), or ``None`` where autograd
    forbids overwriting it (a leaf that needs a gradient, or a view) and no inverse
    is at hand."""
    grad = torch.is_grad_enabled() and (rhs.requires_grad or upper.requires_grad)
    if not grad:
        if inverse is not None:
            return triangular.whiten_by_inverse_(rhs, inverse)
        torch.linalg.solve_triangular(upper, rhs.mT, upper=True, left=False, out=rhs.mT)
        return rhs
    if rhs._is_view() or (rhs.grad_fn is None and rhs.requires_grad):
        if inverse is None:
            return None
        rhs = rhs.clone()
    if inverse is not None:  # (upper needs no gradient here: inverse_applicable)
        return triangular.WhitenProduct.apply(rhs, inverse)
    return _WhitenInPlace.apply(upper, rhs)


class _WhitenInPlace(torch.autograd.Function):
    r""":math:`V = U^{-\top} R` solved in the memory of ``R`` (a temporary), differentiably.

    With :math:`H = U^{-1} \bar V`: :math:`\bar R = H` and
    :math:`\bar U = -\mathrm{triu}(V H^\top)`. Autograd's own solve would copy
    ``R`` into a new `m x q` output (at m = q = 1000 about 1-3 ms of copying and
    page faults, a tenth of the posterior).
    """

    @staticmethod
    def forward(ctx, upper, rhs):  # type: ignore[override]
        torch.linalg.solve_triangular(upper, rhs.mT, upper=True, left=False, out=rhs.mT)
        ctx.mark_dirty(rhs)
        ctx.save_for_backward(upper, rhs if ctx.needs_input_grad[0] else None)
        return rhs

    @staticmethod
    def backward(ctx, grad):  # type: ignore[override]
        upper, V = ctx.saved_tensors
        H = torch.linalg.solve_triangular(upper, grad, upper=True)  # U H = grad
        grad_upper = None if V is None else -(V @ H.mT).triu()
        return grad_upper, H
