r"""A fused Gram matrix of pair observations under a scaled RBF kernel.

Fitting hyperparameters spends much of its time on the kernel: every evidence
evaluation forms :math:`K = s \exp(-\tfrac12 \|(x_i - x_j) / \ell\|^2)` over all
`n x n` training pairs, gathers :math:`M = \tilde A K \tilde A^\top` from it and
back-propagates through both; through GPyTorch modules and autograd that is
about twenty passes over `n x n` memory plus scatters. :func:`rbf_pair_gram`
computes the same :math:`M` from the three distinct winner/loser blocks

.. math::

    M = s\,(E_{ww} - E_{wl} - E_{wl}^\top + E_{ll}) \oslash (s_k s_l), \qquad
    (E_{ab})_{kl} = \exp(-\tfrac12 \|z_{a_k} - z_{b_l}\|^2), \quad z = x / \ell,

each one matrix product of augmented inputs and one ``exp``, and returns the
gradients analytically: with :math:`B = (G \oslash (s_k s_l)) \odot E_{ab}` for
each block,
:math:`\partial L / \partial s = \pm\sum_{kl} B_{kl}` and
:math:`\partial L / \partial \ell_d = \pm\frac{s}{\ell_d}\sum_{kl} B_{kl}
(z_{a_k d} - z_{b_l d})^2`, all from one product :math:`B\,[z_b, z_b^2, 1]`.
:func:`fused_pair_gram` uses it for the exact kernel type
``ScaleKernel(RBFKernel)`` (the default) and returns ``None`` for any other
kernel, which then goes through GPyTorch and autograd.
"""

from __future__ import annotations

from typing import Any

import torch
from gpytorch.kernels import RBFKernel, ScaleKernel
from torch import Tensor

from prefopt.models.laplace import PairObservations

__all__ = ["fused_pair_cross", "fused_pair_gram", "rbf_pair_gram"]


def _rbf_block(Za: Tensor, Zb: Tensor, same: bool = False) -> Tensor:
    r""":math:`\exp(-\tfrac12 \|z_a - z_b\|^2)`: `batch x m x d`, `batch x q x d` -> `... x m x q`.

    One matrix product of the augmented inputs :math:`[z_a, -\tfrac12|z_a|^2, 1]`
    and :math:`[z_b, 1, -\tfrac12|z_b|^2]` gives the exponent; ``same`` marks the
    diagonal as exact zeros (an item with itself).
    """
    na = -0.5 * (Za * Za).sum(-1, keepdim=True)  # batch x m x 1
    nb = -0.5 * (Zb * Zb).sum(-1, keepdim=True)  # batch x q x 1
    left = torch.cat([Za, na, torch.ones_like(na)], -1)
    right = torch.cat([Zb, torch.ones_like(nb), nb], -1)
    E = left @ right.transpose(-1, -2)
    if same:
        E.diagonal(dim1=-2, dim2=-1).zero_()
    if E.requires_grad:  # e.g. posterior at test points that need gradients
        return E.clamp_max(0.0).exp()
    return E.clamp_max_(0.0).exp_()


class _RBFPairGram(torch.autograd.Function):
    """``M`` from ``(Z_w, Z_l)`` and the scales; gradients for the hyperparameters only.

    The three distinct blocks :math:`E_{ww}, E_{wl}, E_{ll}` of the kernel between
    winners and losers are formed directly (:math:`E_{lw} = E_{wl}^\top`), without
    the `n x n` kernel matrix or gathers from it.
    """

    @staticmethod
    def forward(ctx, X, lengthscale, outputscale, obs, nugget):  # type: ignore[override]
        Z = X / lengthscale  # batch x n x d
        Z = Z - Z.mean(-2, keepdim=True)  # as GPyTorch: better conditioned distances
        batch, m, d = Z.shape[:-2], obs.winners.shape[-1], Z.shape[-1]
        w = obs.winners.expand(*batch, m).unsqueeze(-1).expand(*batch, m, d)
        l_ = obs.losers.expand(*batch, m).unsqueeze(-1).expand(*batch, m, d)
        Zw, Zl = Z.gather(-2, w), Z.gather(-2, l_)  # batch x m x d
        E_ww, E_wl, E_ll = _rbf_block(Zw, Zw, True), _rbf_block(Zw, Zl), _rbf_block(Zl, Zl, True)
        C = E_ww - E_wl
        C.sub_(E_wl.transpose(-1, -2)).add_(E_ll)  # A E A^T, unscaled
        s = outputscale.unsqueeze(-1).unsqueeze(-1)  # batch x 1 x 1
        inv_scale = obs.inv_scale
        first = inv_scale.reshape(-1)[:1]
        if first.numel() and bool((inv_scale == first).all()):  # one noise: a scalar factor
            inv = (first * first).reshape(())
            M = C.mul_(s * inv)
        else:
            inv = inv_scale.unsqueeze(-1) * inv_scale.unsqueeze(-2)  # batch x m x m
            M = C.mul_(s).mul_(inv)
        if nugget > 0:
            Xw, Xl = X.gather(-2, w), X.gather(-2, l_)
            same = [
                (a.unsqueeze(-2) == b.unsqueeze(-3)).all(-1)
                for a, b in ((Xw, Xw), (Xw, Xl), (Xl, Xw), (Xl, Xl))
            ]
            delta = same[0].to(M) - same[1].to(M) - same[2].to(M) + same[3].to(M)
            M = M + nugget * delta * inv
        ctx.save_for_backward(Zw, Zl, E_ww, E_wl, E_ll, inv, lengthscale, outputscale)
        return M

    @staticmethod
    def backward(ctx, G):  # type: ignore[override]
        Zw, Zl, E_ww, E_wl, E_ll, inv, lengthscale, outputscale = ctx.saved_tensors
        # M is symmetric in every hyperparameter, so only H = G + G^T matters; each
        # block's sum_kl B_kl (za_k - zb_l)^2, B = H * E / 2 (ww, ll: symmetric) or
        # H * E (wl, which also stands for lw), comes from one product B [zb, (zb^2,) 1]
        H = G + G.transpose(-1, -2)  # batch x m x m
        if inv.dim() > 0:
            H = H.mul_(inv)
        d = Zw.shape[-1]
        ones = torch.ones_like(Zw[..., :1])
        grad_s = torch.zeros_like(H[..., 0, 0])
        quad = torch.zeros_like(Zw[..., 0, :])  # batch x d
        for E, Z in ((E_ww, Zw), (E_ll, Zl)):
            # symmetric B: sum_kl B_kl (z_k - z_l)^2 = 2 sum_k z_k^2 (B1)_k - 2 sum_k z_k (Bz)_k
            P = (H * E) @ torch.cat([Z, ones], -1)  # batch x m x (d+1), = 2 B [z, 1]
            Bz, B1 = P[..., :d], P[..., d:]
            grad_s = grad_s + 0.5 * B1.sum((-2, -1))
            quad = quad + ((B1 * Z * Z).sum(-2) - (Z * Bz).sum(-2))
        P = (H * E_wl) @ torch.cat([Zl, Zl * Zl, ones], -1)  # batch x m x (2d+1)
        Bz, Bz2, B1 = P[..., :d], P[..., d : 2 * d], P[..., 2 * d :]
        grad_s = grad_s - B1.sum((-2, -1))
        quad = quad - ((B1 * Zw * Zw).sum(-2) + Bz2.sum(-2) - 2.0 * (Zw * Bz).sum(-2))
        if inv.dim() == 0:
            grad_s, quad = grad_s * inv, quad * inv
        s = outputscale.unsqueeze(-1)
        grad_ls = (s * quad).unsqueeze(-2) / lengthscale  # batch x 1 x d
        grad_ls = _reduce_to(grad_ls, lengthscale.shape)
        return None, grad_ls, _reduce_to(grad_s, outputscale.shape), None, None


def _reduce_to(grad: Tensor, shape: torch.Size) -> Tensor:
    """Sum a broadcast gradient back to ``shape``."""
    while grad.dim() > len(shape):
        grad = grad.sum(0)
    for i, (g, s) in enumerate(zip(grad.shape, shape)):
        if s == 1 and g != 1:
            grad = grad.sum(i, keepdim=True)
    return grad


def rbf_pair_gram(
    X: Tensor,
    lengthscale: Tensor,
    outputscale: Tensor,
    obs: PairObservations,
    nugget: float = 0.0,
) -> Tensor:
    r""":math:`\tilde A K \tilde A^\top` for :math:`K = s\,\mathrm{RBF}_\ell + \sigma_n^2 \delta`.

    Args:
        X: `batch x n x d` training inputs (no gradient is returned for them).
        lengthscale: `batch x 1 x d` (or `batch x 1 x 1`) lengthscales.
        outputscale: `batch` outputscales.
        obs: The pair observations (winners, losers, scales).
        nugget: Constant added where two inputs are equal.

    Returns:
        `batch x m x m` Gram matrix, differentiable in ``lengthscale`` and
        ``outputscale``.
    """
    batch = torch.broadcast_shapes(X.shape[:-2], lengthscale.shape[:-2], outputscale.shape)
    X = X.expand(*batch, *X.shape[-2:])
    return _RBFPairGram.apply(X, lengthscale, outputscale, obs, nugget)


def _scaled_rbf(covar_module: Any, X: Tensor) -> tuple[Tensor, Tensor] | None:
    """``(lengthscale, outputscale)`` if the kernel is exactly ``ScaleKernel(RBFKernel)``."""
    if type(covar_module) is not ScaleKernel or covar_module.active_dims is not None:
        return None
    base = covar_module.base_kernel
    if type(base) is not RBFKernel or base.active_dims is not None:
        return None
    ls = base.lengthscale  # kbatch x 1 x (d or 1)
    if ls.shape[-1] not in (1, X.shape[-1]):
        return None
    return ls, covar_module.outputscale


def fused_pair_cross(
    covar_module: Any, X: Tensor, Xt: Tensor, obs: PairObservations, nugget: float
) -> Tensor | None:
    r""":math:`\tilde A K(X, X_*)` (`batch x m x q`) for ``ScaleKernel(RBFKernel)``, else ``None``.

    Two `m x q` kernel blocks (winners and losers against the test points) instead
    of the `n x q` kernel and gathers from it; differentiable by autograd in
    ``Xt`` and the hyperparameters.

    Args:
        covar_module: The kernel.
        X: `batch x n x d` training inputs.
        Xt: `batch' x q x d` test inputs (batch dims broadcast).
        obs: The pair observations.
        nugget: Constant added where a training and a test input are equal.
    """
    hyper = _scaled_rbf(covar_module, X)
    if hyper is None or X.requires_grad:
        return None
    ls, s = hyper
    Z, Zt = X / ls, Xt / ls
    shift = Z.mean(-2, keepdim=True)  # same shift for both sides: better conditioned
    Z, Zt = Z - shift, Zt - shift
    batch, m, d = Z.shape[:-2], obs.winners.shape[-1], Z.shape[-1]
    batch = torch.broadcast_shapes(batch, obs.winners.shape[:-1])
    Z = Z.expand(*batch, *Z.shape[-2:])
    w = obs.winners.expand(*batch, m).unsqueeze(-1).expand(*batch, m, d)
    l_ = obs.losers.expand(*batch, m).unsqueeze(-1).expand(*batch, m, d)
    C = _rbf_block(Z.gather(-2, w), Zt) - _rbf_block(Z.gather(-2, l_), Zt)  # batch x m x q
    C = C * (s.unsqueeze(-1).unsqueeze(-1) * obs.inv_scale.unsqueeze(-1))
    if nugget > 0:
        Xb = X.expand(*batch, *X.shape[-2:])
        Xw, Xl = Xb.gather(-2, w), Xb.gather(-2, l_)
        Xq = Xt.unsqueeze(-3)  # batch' x 1 x q x d
        delta = (Xw.unsqueeze(-2) == Xq).all(-1).to(C) - (Xl.unsqueeze(-2) == Xq).all(-1).to(C)
        C = C + nugget * delta * obs.inv_scale.unsqueeze(-1)
    return C


def fused_pair_gram(
    covar_module: Any, X: Tensor, obs: PairObservations, nugget: float
) -> Tensor | None:
    """:func:`rbf_pair_gram` when ``covar_module`` is exactly ``ScaleKernel(RBFKernel)``.

    Returns ``None`` (use the generic path) for any other kernel, for kernels with
    ``active_dims``, and when ``X`` needs a gradient.
    """
    hyper = _scaled_rbf(covar_module, X)
    if hyper is None or X.requires_grad:
        return None
    return rbf_pair_gram(X, *hyper, obs, nugget)
