r"""Laplace predictions at test points: the mean and the whitened cross-covariance."""

from __future__ import annotations

import torch
from torch import Tensor

from prefopt.models.laplace.state import LaplaceState
from prefopt.models.laplace.whitening import whiten

__all__ = ["curved_rows", "posterior_moments", "posterior_root"]


def posterior_root(state: LaplaceState, cross: Tensor) -> tuple[Tensor, Tensor]:
    r"""Laplace predictive mean and the whitened cross-covariance at test points.

    The predictive covariance is :math:`K_{**} - V^\top V` with
    :math:`V = L^{-1} \Lambda^{1/2} \tilde A K(X, X_*)`; the rows of comparisons
    the mode has saturated (and of padding) are left out of ``V`` where that
    shrinks the triangular solve (they change the covariance by less than double
    rounding; :func:`curved_rows`).

    Args:
        state: The mode (from :func:`find_mode` or :func:`differentiable_state`).
        cross: `... x batch x m x q` ``obs.cross(K(X, X*))`` (leading t-batches share
            the factor and are folded into the columns of one triangular solve).

    Returns:
        ``(mean, V)`` of shapes `... x batch x q` and `... x batch x m' x q`, where
        :math:`m' \le m`.
    """
    mean = (cross.transpose(-1, -2) @ state.beta.unsqueeze(-1)).squeeze(-1)  # batch x q
    sqrt_lam = state.sqrt_lam
    rows = curved_rows(state, cross.shape[-1] * cross.shape[:-2].numel())
    if rows is not None:
        sqrt_lam, cross = sqrt_lam.index_select(-1, rows), cross.index_select(-2, rows)
    return mean, whiten(state, sqrt_lam.unsqueeze(-1) * cross, rows, overwrite_rhs=True)


# a comparison whose curvature share s_k^2 M_kk of B is at most this is left out
# of the whitened cross-covariance (see curved_rows)
_FLAT_SHARE = 1e-18


def curved_rows(state: LaplaceState, columns: int) -> Tensor | None:
    r"""The comparisons that carry likelihood curvature, or ``None`` for all of them.

    A comparison the mode has saturated (a clear winner: :math:`\lambda_k \approx 0`)
    or a weight-0 padding row has :math:`s_k^2 M_{kk} \le 10^{-18}`. Its row and
    column of :math:`B = I + S M S` are then :math:`e_k` up to :math:`10^{-9}`, so
    the factor of the other rows' block is that block of the full factor (a
    triangular matrix stays triangular on an ordered subset of its indices) to
    :math:`O(10^{-18})`, and its whitened row :math:`s_k (\tilde A k_*)_k` is below
    :math:`10^{-9} \sqrt{k_{**}}`: leaving such rows out changes the predictive
    covariance by :math:`O(10^{-18}) k_{**}`, below double rounding, and shrinks the
    triangular solve, the posterior's main cost, from :math:`m^2 q` to :math:`m'^2 q`.
    Rows are kept where any batch member needs them. ``None`` (no reduction) when
    the Gram matrix is unknown, when fewer than 5% of the rows are flat, or when
    the solve is too small (``columns`` right-hand sides) to repay the gather.
    """
    m = state.sqrt_lam.shape[-1]
    if state.gram is None or columns < 32 or m < 64:
        return None
    with torch.no_grad():
        share = state.sqrt_lam.detach().square() * state.gram.diagonal(dim1=-2, dim2=-1)
        keep = (share > _FLAT_SHARE).reshape(-1, m).any(0)
        if int(keep.sum()) > 0.95 * m:
            return None
        return keep.nonzero().squeeze(-1)


def posterior_moments(
    state: LaplaceState, cross: Tensor, prior_cov: Tensor, prior_mean: Tensor | None = None
) -> tuple[Tensor, Tensor]:
    r"""Laplace predictive mean and (dense) covariance at test points.

    Args:
        state: The mode (from :func:`find_mode` or :func:`differentiable_state`).
        cross: `batch x m x q` ``obs.cross(K(X, X*))``.
        prior_cov: `batch x q x q` prior covariance :math:`K(X_*, X_*)`.
        prior_mean: `batch x q` prior mean at the test points (default 0).

    Returns:
        ``(mean, cov)`` of shapes `batch x q` and `batch x q x q`.
    """
    mean, V = posterior_root(state, cross)
    if prior_mean is not None:
        mean = mean + prior_mean
    return mean, prior_cov - V.transpose(-1, -2) @ V
