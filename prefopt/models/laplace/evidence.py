r"""The Laplace evidence and its analytic gradient with respect to the Gram matrix."""

from __future__ import annotations

import torch
from torch import Tensor

from prefopt.exceptions import UnsupportedError
from prefopt.models.laplace.solver import find_mode
from prefopt.models.laplace.state import LaplaceState, _mv, _psi, chol_inverse
from prefopt.models.likelihoods import ComparisonLikelihood

__all__ = ["evidence_gradient", "evidence_value", "laplace_evidence", "log_evidence"]


def log_evidence(
    M: Tensor, state: LaplaceState, likelihood: ComparisonLikelihood, weights: Tensor
) -> Tensor:
    r"""Laplace approximation of :math:`\log p(y \mid \theta)` (`batch`).

    Pass the state from :func:`differentiable_state` for hyperparameter gradients.
    :math:`\Psi` reads the likelihood's
    :meth:`~prefopt.models.likelihoods.ComparisonLikelihood.evidence_log_link`, as
    :func:`evidence_value` and the models' evidence do.
    """
    z = _mv(M, state.beta)
    psi = _psi(state.beta, z, weights, likelihood.evidence_log_link(z))
    return psi - state.chol.diagonal(dim1=-2, dim2=-1).log().sum(-1)


class _Evidence(torch.autograd.Function):
    r"""Laplace evidence as a function of :math:`M` with its analytic gradient.

    With :math:`\hat\beta` the mode, :math:`S = \Lambda^{1/2}` and
    :math:`\nu = (I + \Lambda M)^{-1}\gamma`,
    :math:`\gamma_k = (1 - (B^{-1})_{kk})\, \lambda'_k / (2 \lambda_k)`, the
    gradient is :math:`\tfrac12 \hat\beta\hat\beta^\top - \tfrac12 S B^{-1} S
    - \mathrm{sym}(\hat\beta \nu^\top)` (envelope theorem for :math:`\Psi`; the
    implicit function theorem for the mode inside :math:`\log|B|`). It reuses the
    mode's Cholesky factor: one ``cholesky_inverse`` instead of differentiating
    through factorizations.
    """

    @staticmethod
    def forward(ctx, M, beta, chol, sqrt_lam, z, weights, likelihood, state):  # type: ignore[override]
        ctx.save_for_backward(beta, chol, sqrt_lam, z, weights)
        ctx.likelihood, ctx.state = likelihood, state
        return evidence_value(beta, z, chol, weights, likelihood)

    @staticmethod
    def backward(ctx, grad):  # type: ignore[override]
        beta, chol, s, z, weights = ctx.saved_tensors
        G = evidence_gradient(beta, chol, s, z, weights, ctx.likelihood, grad, ctx.state)
        return G, None, None, None, None, None, None, None


def evidence_value(
    beta: Tensor, z: Tensor, chol: Tensor, weights: Tensor, likelihood: ComparisonLikelihood
) -> Tensor:
    r""":math:`\Psi(\hat\beta) - \log|L|` at the mode (`batch`), all inputs `batch x m (x m)`.

    :math:`\Psi` reads the likelihood's :meth:`~ComparisonLikelihood.evidence_log_link`
    (the clamped log-likelihood of a clamped link, as ``PairwiseGP``'s evidence).
    """
    psi = _psi(beta, z, weights, likelihood.evidence_log_link(z))
    return psi - chol.diagonal(dim1=-2, dim2=-1).log().sum(-1)


def evidence_gradient(
    beta: Tensor,
    chol: Tensor,
    s: Tensor,
    z: Tensor,
    weights: Tensor,
    likelihood: ComparisonLikelihood,
    grad: Tensor,
    state: LaplaceState | None = None,
) -> Tensor:
    r"""``grad`` times the evidence gradient :math:`G = \partial \log q / \partial M`.

    :math:`G = -\tfrac12 Q + \tfrac12 (a a^\top - \nu\nu^\top)` with
    :math:`Q = S B^{-1} S`, :math:`\nu = (I + \Lambda M)^{-1}\gamma` and
    :math:`a = \hat\beta - \nu` (see :class:`_Evidence`): symmetric by
    construction. :math:`Q` is also stored, unscaled, as ``state.dual_cov`` for
    the next solve's chord steps.

    For a clamped link saturated at the mode (:meth:`~ComparisonLikelihood.saturation`:
    rows ``flat`` where the evidence's log-likelihood is flat, curvature
    :math:`\Lambda_e` in excess of the slope's derivative) the gradient is
    ``PairwiseGP``'s, whose evidence is differentiated through two Newton steps
    from its detached mode (:func:`~prefopt.models.laplace.pairwise_gp_state`):
    with :math:`e = \hat\beta` on the flat rows (0 elsewhere) and
    :math:`R^\top = (I + \Lambda M)^{-1} = I - Q M`, it adds
    :math:`\mathrm{sym}(c\,\hat\beta^\top)`,
    :math:`c = -R^\top (e + \Lambda_e M R^\top e)`: the change of the clamped
    log-likelihood and of the prior term along the second step (the
    :math:`\log|B|` term is differentiated along the first, as above).

    Args:
        beta, chol, s, z, weights: The mode (`batch x m`, ``chol`` `batch x m x m`).
        grad: `batch` incoming gradient of the evidence.
        state: The mode's state (its ``dual_cov`` is filled in); its ``gram``
            (:math:`M`) is needed where a clamped link saturates.

    Returns:
        `batch x m x m`.
    """
    if chol.shape[-1] == 0:  # no comparisons: the evidence is 0 for any M
        return chol.new_zeros(chol.shape)
    B_inv = chol_inverse(chol)  # batch x m x m
    curv, d_curv = likelihood.curvature_terms(z)
    active = (weights > 0) & (s > 0)
    ratio = torch.where(active, d_curv / curv.clamp_min(1e-300), 0.0)
    gamma = (1.0 - B_inv.diagonal(dim1=-2, dim2=-1)) * 0.5 * ratio  # batch x m
    q = torch.where(active, gamma / s.clamp_min(1e-300), 0.0)  # S^-1 gamma
    nu = s * (B_inv @ q.unsqueeze(-1)).squeeze(-1)  # (I + Lam M)^-1 gamma
    Q = B_inv.mul_(s.unsqueeze(-1)).mul_(s.unsqueeze(-2))  # S B^-1 S, in place
    if state is not None:
        state.dual_cov = Q.detach()
    a = beta - nu
    # scaled by grad: one new m x m tensor (Q stays intact) plus one rank-2 product
    g = 0.5 * grad.unsqueeze(-1)  # batch x 1
    m = Q.shape[-1]
    U = torch.stack([a, nu], -1).reshape(-1, m, 2)
    V = torch.stack([g * a, -g * nu], -1).reshape(-1, m, 2)
    saturation = likelihood.saturation(z)
    if saturation is not None and bool((saturation[0] & active).any()):
        if state is None or state.gram is None:
            raise UnsupportedError(
                "The evidence gradient of a clamped link with rows beyond its clamp needs "
                "the Gram matrix: pass a LaplaceState whose `gram` is set (got "
                f"{'no state' if state is None else 'state.gram = None'})."
            )
        M = state.gram
        e = torch.where(saturation[0] & active, beta, 0.0)
        t = e - _mv(Q, _mv(M, e))  # R^T e
        u = e + weights * saturation[1] * _mv(M, t)
        c = -(u - _mv(Q, _mv(M, u)))  # batch x m
        # sym(c beta^T) scaled by grad: two more rank-1 terms
        U = torch.cat([U, torch.stack([c, beta], -1).reshape(-1, m, 2)], -1)
        V = torch.cat([V, torch.stack([g * beta, g * c], -1).reshape(-1, m, 2)], -1)
    G = (Q * -g.unsqueeze(-1)).reshape(-1, m, m).baddbmm_(U, V.mT)
    return G.reshape(Q.shape)


def laplace_evidence(
    M: Tensor,
    likelihood: ComparisonLikelihood,
    weights: Tensor,
    *,
    init: Tensor | None = None,
    tol: float = 1e-10,
    max_iter: int = 100,
    previous: LaplaceState | None = None,
) -> tuple[Tensor, LaplaceState]:
    r"""Laplace log evidence (`batch`) with an analytic gradient with respect to ``M``.

    The mode is found without autograd (warm-started from ``init``); the gradient
    flows into ``M`` (and through it into the kernel hyperparameters) by
    :class:`_Evidence`. Returns the evidence and the (detached) state.
    """
    state = find_mode(
        M, likelihood, weights, init=init, tol=tol, max_iter=max_iter, previous=previous
    )
    w = weights.detach().to(M).expand_as(state.beta)
    value = _Evidence.apply(
        M, state.beta, state.chol, state.sqrt_lam, state.z, w, likelihood, state
    )
    return value, state
