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

each one matrix product of augmented inputs and one ``exp2`` (the exponent is
formed in base 2: see ``_LOG2E``), and returns the
gradients analytically: with :math:`B = (G \oslash (s_k s_l)) \odot E_{ab}` for
each block,
:math:`\partial L / \partial s = \pm\sum_{kl} B_{kl}` and
:math:`\partial L / \partial \ell_d = \pm\frac{s}{\ell_d}\sum_{kl} B_{kl}
(z_{a_k d} - z_{b_l d})^2`, all from one product :math:`B\,[z_b, z_b^2, 1]`.
:func:`fused_pair_gram` uses it for the exact kernel type
``ScaleKernel(RBFKernel)`` (the default) and returns ``None`` for any other
kernel, which then goes through GPyTorch and autograd.

Precision at any scale: the products above form
:math:`z_a^\top z_b - \tfrac12|z_a|^2 - \tfrac12|z_b|^2`, whose rounding error is
:math:`O(\epsilon\,|z|^2)`: harmless on the unit cube, but for inputs far from
their mean in lengthscales (points scaled by :math:`10^7` and more with unit
lengthscales) it reaches the exponent's own size, and duplicated points lose
their covariance. Inputs are centred first (as GPyTorch does); where the
centred, scaled inputs still exceed :data:`EXACT_NORM2` in squared norm, every
exponent is formed from the differences :math:`z_a - z_b` instead
(``torch.cdist`` without the matrix-product expansion, and the lengthscale
gradients from the differences too), so that the fused path keeps the relative
accuracy of a direct evaluation at every float64 scale, only slower.
"""

from __future__ import annotations

from typing import Any

import torch
from gpytorch.kernels import RBFKernel, ScaleKernel
from torch import Tensor

from prefopt.data import equal_points
from prefopt.models.laplace import (
    LaplaceState,
    PairObservations,
    curved_rows,
    evidence_gradient,
    evidence_value,
    find_mode,
    posterior_root,
    whiten,
)
from prefopt.models.likelihoods import ComparisonLikelihood

__all__ = [
    "fused_pair_cross",
    "fused_pair_gram",
    "fused_posterior_root",
    "rbf_laplace_evidence",
    "rbf_pair_gram",
]


# log2(e): the kernel's exponents are formed in base 2 and raised with ``exp2``,
# which torch vectorizes (SLEEF) faster than ``exp`` for float64 on x86 CPUs with
# AVX2 or AVX-512 (the figures are in the README). The factor is folded into one
# operand of the exponent's matrix product (one more rounding per operand entry):
# the blocks keep relative
# errors of the same order, O(|E| eps), as with ``exp``.
_LOG2E = 1.4426950408889634

# Above this squared norm of a centred, scaled input, the product expansion of
# the exponent (error about 4 eps |z|^2, here below 1e-10) gives way to
# differences (see the module docstring)
EXACT_NORM2 = 2.0**16


def _far(*Zs: Tensor) -> bool:
    """Whether any of the scaled inputs lies beyond :data:`EXACT_NORM2` (exact path)."""
    return any(Z.numel() > 0 and float((Z.detach() ** 2).sum(-1).amax()) > EXACT_NORM2 for Z in Zs)


def _half_sq_dist(Za: Tensor, Zb: Tensor) -> Tensor:
    r""":math:`\tfrac12\|z_{a,k} - z_{b,l}\|^2` from the differences (`batch x m x q`)."""
    batch = torch.broadcast_shapes(Za.shape[:-2], Zb.shape[:-2])
    Za, Zb = Za.expand(*batch, *Za.shape[-2:]), Zb.expand(*batch, *Zb.shape[-2:])
    D = torch.cdist(Za, Zb, compute_mode="donot_use_mm_for_euclid_dist")  # batch x m x q
    return 0.5 * D * D


def _left(Za: Tensor, log_row: Tensor | None) -> Tensor:
    r""":math:`\log_2 e\,[z_a, \log c - \tfrac12|z_a|^2, 1]` (`batch x m x (d + 2)`)."""
    na = -0.5 * (Za * Za).sum(-1, keepdim=True)  # batch x m x 1
    if log_row is not None:
        na = na + log_row.unsqueeze(-1)
    return torch.cat([Za, na, torch.ones_like(na)], -1).mul_(_LOG2E)


def _right(Zb: Tensor) -> Tensor:
    r""":math:`[z_b, 1, -\tfrac12|z_b|^2]` (`batch x q x (d + 2)`).

    ``_left(Z_a) @ _right(Z_b).mT`` is the base-2 exponent of the kernel block.
    """
    nb = -0.5 * (Zb * Zb).sum(-1, keepdim=True)  # batch x q x 1
    return torch.cat([Zb, torch.ones_like(nb), nb], -1)


def _rbf_block(Za: Tensor, Zb: Tensor, log_row: Tensor | None = None) -> Tensor:
    r""":math:`c_k \exp(-\tfrac12 \|z_{a,k} - z_{b,l}\|^2)`: `... x m x q` blocks.

    ``Za``: `batch x m x d`, ``Zb``: `batch x q x d`.

    One matrix product of the augmented inputs
    :math:`\log_2 e\,[z_a, \log c - \tfrac12|z_a|^2, 1]` and
    :math:`[z_b, 1, -\tfrac12|z_b|^2]` gives the exponent in base 2, with a row factor
    :math:`c_k` (``log_row``: `batch x m` logs; default 1) folded in. The exponent
    is not clamped at 0: where :math:`z_a = z_b` its rounding error is
    :math:`O(|z|^2 \epsilon)` either way.
    """
    if _far(Za, Zb):  # differences, not the expansion (see the module docstring)
        E = -_half_sq_dist(Za, Zb)  # batch x m x q
        if log_row is not None:
            E = E + log_row.unsqueeze(-1)
        E = E * _LOG2E
    else:
        E = _left(Za, log_row) @ _right(Zb).transpose(-1, -2)  # base 2 (see _LOG2E)
    if E.requires_grad:  # e.g. posterior at test points that need gradients
        return E.exp2()
    return E.exp2_()


# elements of each cross block computed at a time (a slab of rows that fits the cache)
_SLAB_ELEMENTS = 1 << 18


def _slab_difference(Zw: Tensor, Zl: Tensor, Zb: Tensor, log_row: Tensor) -> Tensor:
    """The block difference of :func:`_rbf_block_difference`, slab by slab (no autograd)."""
    left_w, left_l = _left(Zw, log_row), _left(Zl, log_row)  # m x (d + 2)
    right_t = _right(Zb).mT.contiguous()  # (d + 2) x q
    m, q = left_w.shape[0], right_t.shape[1]
    rows = max(1, min(m, _SLAB_ELEMENTS // max(q, 1)))
    C = left_w.new_empty(m, q)
    buf = left_w.new_empty(rows, q)
    for i in range(0, m, rows):
        j = min(i + rows, m)
        out, other = C[i:j], buf[: j - i]
        torch.mm(left_w[i:j], right_t, out=out).exp2_()
        torch.mm(left_l[i:j], right_t, out=other).exp2_()
        out.sub_(other)
    return C


class _BlockDifference(torch.autograd.Function):
    """Slabs forward; backward recomputes the blocks (it saves only the inputs)."""

    @staticmethod
    def forward(ctx, Zw, Zl, Zb, log_row):  # type: ignore[override]
        ctx.save_for_backward(Zw, Zl, Zb, log_row)
        return _slab_difference(Zw, Zl, Zb, log_row)

    @staticmethod
    def backward(ctx, G):  # type: ignore[override]
        Zw, Zl, Zb, log_row = saved = ctx.saved_tensors
        need = ctx.needs_input_grad
        # the saved inputs themselves: with create_graph, the gradient stays
        # connected to them (second derivatives)
        with torch.enable_grad():
            C = _rbf_block(Zw, Zb, log_row) - _rbf_block(Zl, Zb, log_row)
            wanted = [t for t, n in zip(saved, need) if n]
            grads = iter(torch.autograd.grad(C, wanted, G, create_graph=torch.is_grad_enabled()))
        return tuple(next(grads) if n else None for n in need)


def _rbf_block_difference(Zw: Tensor, Zl: Tensor, Zb: Tensor, log_row: Tensor) -> Tensor:
    r"""``_rbf_block(Zw, Zb, log_row) - _rbf_block(Zl, Zb, log_row)`` (`m x q`, or batched).

    Unbatched, it is computed in slabs of rows, each slab's two blocks in a reused
    buffer: the product, ``exp2`` and difference of a slab run in cache, and no
    `m x q` temporaries are allocated. Where gradients are needed (by default for
    a model's hyperparameters) the backward pass recomputes the blocks.
    """
    if Zw.dim() != 2 or Zl.dim() != 2 or Zb.dim() != 2 or log_row.dim() != 1 or _far(Zw, Zl, Zb):
        return _rbf_block(Zw, Zb, log_row) - _rbf_block(Zl, Zb, log_row)
    needs_grad = torch.is_grad_enabled() and any(t.requires_grad for t in (Zw, Zl, Zb, log_row))
    if needs_grad:
        return _BlockDifference.apply(Zw, Zl, Zb, log_row)
    return _slab_difference(Zw, Zl, Zb, log_row)


def _scaled_pairs(
    X: Tensor, lengthscale: Tensor, obs: PairObservations
) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    r"""``(Z_w, Z_l, shift, X_w, X_l)``: the winners' and losers' inputs, scaled and centred.

    :math:`z = x / \ell - \bar z` (as GPyTorch: better conditioned distances), the
    shift :math:`\bar z` (`batch x 1 x d`, for other points on the same scale) and
    the unscaled winner and loser inputs (for the nugget); all `batch x m x d`.
    """
    Z = X / lengthscale  # batch x n x d
    shift = Z.mean(-2, keepdim=True)
    Z = Z - shift
    batch = torch.broadcast_shapes(Z.shape[:-2], obs.winners.shape[:-1])
    m, d = obs.winners.shape[-1], Z.shape[-1]
    Z, X = Z.expand(*batch, *Z.shape[-2:]), X.expand(*batch, *X.shape[-2:])
    w = obs.winners.expand(*batch, m).unsqueeze(-1).expand(*batch, m, d)
    l_ = obs.losers.expand(*batch, m).unsqueeze(-1).expand(*batch, m, d)
    return Z.gather(-2, w), Z.gather(-2, l_), shift, X.gather(-2, w), X.gather(-2, l_)


def _scaled_blocks(
    X: Tensor, lengthscale: Tensor, outputscale: Tensor, obs: PairObservations, nugget: float
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """``(M, Z_w, Z_l, E)``: the Gram matrix, the scaled inputs and the 3 scaled blocks."""
    Zw, Zl, _, Xw, Xl = _scaled_pairs(X, lengthscale, obs)  # batch x m x d
    batch, m = Zw.shape[:-2], Zw.shape[-2]
    # log of each row's factor sqrt(s) c_k: the exponent of block (a, b) at (k, l)
    # is z_a,k . z_b,l + a_k + b_l with a_k = log(sqrt(s) c_k) - |z_a,k|^2 / 2
    # (E holds it times log2(e), for exp2)
    log_c = obs.inv_scale.log() + 0.5 * outputscale.log().unsqueeze(-1)  # batch x m
    log_c = log_c.expand(*batch, m).unsqueeze(-1)  # batch x m x 1
    ones = torch.ones_like(log_c)
    aw = log_c - 0.5 * (Zw * Zw).sum(-1, keepdim=True)
    al = log_c - 0.5 * (Zl * Zl).sum(-1, keepdim=True)
    left_w, left_l = torch.cat([Zw, aw, ones], -1), torch.cat([Zl, al, ones], -1)
    right_w, right_l = torch.cat([Zw, ones, aw], -1), torch.cat([Zl, ones, al], -1)
    if _far(Zw, Zl):  # differences, not the expansion (see the module docstring)
        logs = log_c + log_c.mT  # batch x m x m
        E = torch.stack(
            [logs - _half_sq_dist(a, b) for a, b in ((Zw, Zw), (Zw, Zl), (Zl, Zl))]
        ).mul_(_LOG2E)  # 3 x batch x m x m, base-2 exponents
    else:
        left = torch.stack([left_w, left_w, left_l]).mul_(_LOG2E)  # base-2 exponents
        E = left @ torch.stack([right_w, right_l, right_l]).mT
    # an item with itself: the exact exponent (no cancellation in |z|^2 terms)
    diag = (2.0 * _LOG2E) * log_c.squeeze(-1)
    E[0].diagonal(dim1=-2, dim2=-1).copy_(diag)
    E[2].diagonal(dim1=-2, dim2=-1).copy_(diag)
    E = E.exp2_()  # 3 x batch x m x m: s c_k c_l exp(-|z_a,k - z_b,l|^2 / 2)
    M = E[0] - E[1]
    M.sub_(E[1].mT).add_(E[2])
    if nugget > 0:
        inv = obs.inv_scale.unsqueeze(-1) * obs.inv_scale.unsqueeze(-2)  # batch x m x m
        same = [equal_points(a, b) for a, b in ((Xw, Xw), (Xw, Xl), (Xl, Xw), (Xl, Xl))]
        delta = same[0].to(M) - same[1].to(M) - same[2].to(M) + same[3].to(M)
        M = M + nugget * delta * inv
    return M, Zw, Zl, E


class _RBFPairGram(torch.autograd.Function):
    r"""``M`` from ``(Z_w, Z_l)`` and the scales; gradients for the hyperparameters only.

    The three distinct blocks :math:`E_{ww}, E_{wl}, E_{ll}` of the kernel between
    winners and losers (:math:`E_{lw} = E_{wl}^\top`) come from one batched
    product of augmented inputs and one ``exp2`` (base-2 exponents), with the
    outputscale and the comparison scales folded into the exponent
    (:math:`s\,c_k c_l\,e^{x} = e^{x + \log s + \log c_k + \log c_l}`), so
    that each block is already scaled; no `n x n` kernel matrix or gathers from it.
    """

    @staticmethod
    def forward(ctx, X, lengthscale, outputscale, obs, nugget):  # type: ignore[override]
        M, Zw, Zl, E = _scaled_blocks(X, lengthscale, outputscale, obs, nugget)
        ctx.save_for_backward(Zw, Zl, E, lengthscale, outputscale)
        return M

    @staticmethod
    def backward(ctx, G):  # type: ignore[override]
        Zw, Zl, E, lengthscale, outputscale = ctx.saved_tensors
        # M is symmetric in every hyperparameter, so only H = G + G^T matters:
        # dL = sum H * (dE_ww / 2 - dE_wl + dE_ll / 2)
        grad_ls, grad_s = _block_gradients(
            E, G + G.mT, (0.5, -1.0, 0.5), Zw, Zl, lengthscale, outputscale
        )
        return None, grad_ls, grad_s, None, None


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


def _block_gradients(
    E: Tensor,
    W: Tensor,
    coef: tuple[float, float, float],
    Zw: Tensor,
    Zl: Tensor,
    lengthscale: Tensor,
    outputscale: Tensor,
) -> tuple[Tensor, Tensor]:
    r"""Gradients of :math:`\sum_b c_b \sum_{kl} W_{kl} E_{b,kl}` for the hyperparameters.

    With :math:`\partial E/\partial s = E / s` and
    :math:`\partial E_{kl}/\partial \ell_j = E_{kl} (z_{a,kj} - z_{b,lj})^2 / \ell_j`,
    each block's :math:`\sum_{kl} B_{kl} (z_{a,k} - z_{b,l})^2` (``B = W * E``)
    comes from one product :math:`B\,[z_b, z_b^2, 1]`.

    Args:
        E: `3 x batch x m x m` scaled blocks (ww, wl, ll); W: `batch x m x m`.
        coef: The blocks' weights :math:`c_b`.
        Zw, Zl: `batch x m x d` scaled inputs.

    Returns:
        ``(grad_lengthscale, grad_outputscale)`` in the parameters' shapes.
    """
    d = Zw.shape[-1]
    Za, Zb = torch.stack([Zw, Zw, Zl]), torch.stack([Zw, Zl, Zl])  # 3 x batch x m x d
    ones = torch.ones_like(Zb[..., :1])
    aug = torch.cat([Zb.mT, (Zb * Zb).mT, ones.mT], -2)  # 3 x batch x (2d+1) x m
    # computed as (aug^T B^T)^T: the same product, but MKL runs a skinny matrix on
    # the left of a transposed square one about twice as fast as the other way round
    # one block at a time: an m x m temporary, reused, instead of three at once
    P = torch.stack([(aug[b] @ (E[b] * W).mT).mT for b in range(3)])  # 3 x batch x m x (2d+1)
    Bz, Bz2, B1 = P[..., :d], P[..., d : 2 * d], P[..., 2 * d :]
    if _far(Zw, Zl):  # sum_kl B_kl (z_a,kj - z_b,lj)^2 from the differences, dim by dim
        B = E * W  # 3 x batch x m x m
        diffs = [Za[..., :, None, j] - Zb[..., None, :, j] for j in range(d)]
        quad = torch.stack([(B * D * D).sum((-2, -1)) for D in diffs], -1)  # 3 x batch x d
    else:
        quad = (B1 * Za * Za).sum(-2) + Bz2.sum(-2) - 2.0 * (Za * Bz).sum(-2)  # 3 x batch x d
    total = B1.sum((-2, -1))  # 3 x batch
    c = torch.tensor(coef, dtype=E.dtype, device=E.device)
    quad = (c.view(3, *([1] * (quad.dim() - 1))) * quad).sum(0)  # batch x d
    total = (c.view(3, *([1] * (total.dim() - 1))) * total).sum(0)  # batch
    grad_ls = quad.unsqueeze(-2) / lengthscale  # batch x 1 x d
    return _reduce_to(grad_ls, lengthscale.shape), _reduce_to(
        total / outputscale, outputscale.shape
    )


class _RBFEvidence(torch.autograd.Function):
    r"""Laplace evidence as a function of the lengthscales and the outputscale.

    :func:`rbf_pair_gram` followed by :func:`~prefopt.models.laplace.laplace_evidence`
    in one node: the evidence gradient
    :math:`G = \tfrac g2 (-Q + a a^\top - \nu\nu^\top)`
    (:func:`~prefopt.models.laplace.evidence_gradient`) is symmetric by
    construction, so it meets the kernel blocks without the symmetrization
    :class:`_RBFPairGram` needs for an arbitrary incoming gradient, and without a
    second autograd node.
    """

    @staticmethod
    def forward(ctx, lengthscale, outputscale, X, obs, nugget, likelihood, weights, solve, out):  # type: ignore[override]
        M, Zw, Zl, E = _scaled_blocks(X, lengthscale, outputscale, obs, nugget)
        state = solve(M)
        out.append(state)
        w = weights.to(M).expand_as(state.beta)
        ctx.save_for_backward(
            Zw, Zl, E, lengthscale, outputscale, state.beta, state.chol, state.sqrt_lam, state.z, w
        )
        ctx.likelihood, ctx.state = likelihood, state
        return evidence_value(state.beta, state.z, state.chol, w, likelihood)

    @staticmethod
    def backward(ctx, grad):  # type: ignore[override]
        Zw, Zl, E, lengthscale, outputscale, beta, chol, s, z, w = ctx.saved_tensors
        G = evidence_gradient(beta, chol, s, z, w, ctx.likelihood, grad, ctx.state)
        # M = E_ww - E_wl - E_wl^T + E_ll and G symmetric: block weights 1, -2, 1
        grad_ls, grad_s = _block_gradients(E, G, (1.0, -2.0, 1.0), Zw, Zl, lengthscale, outputscale)
        return grad_ls, grad_s, *([None] * 7)


def rbf_laplace_evidence(
    covar_module: Any,
    X: Tensor,
    obs: PairObservations,
    nugget: float,
    likelihood: ComparisonLikelihood,
    weights: Tensor,
    **find_mode_kwargs: Any,
) -> tuple[Tensor, LaplaceState] | None:
    """:func:`~prefopt.models.laplace.laplace_evidence` of the fused Gram matrix.

    For ``ScaleKernel(RBFKernel)`` (else ``None``): the evidence (`batch`),
    differentiable in the lengthscales and the outputscale, and the mode's
    :class:`~prefopt.models.laplace.LaplaceState` (``find_mode_kwargs`` go to
    :func:`~prefopt.models.laplace.find_mode`).
    """
    hyper = _scaled_rbf(covar_module, X)
    if hyper is None or X.requires_grad:
        return None
    ls, s = hyper
    batch = torch.broadcast_shapes(X.shape[:-2], ls.shape[:-2], s.shape)
    X = X.expand(*batch, *X.shape[-2:])
    out: list[LaplaceState] = []

    def solve(M: Tensor) -> LaplaceState:
        return find_mode(M, likelihood, weights, **find_mode_kwargs)

    value = _RBFEvidence.apply(ls, s, X, obs, nugget, likelihood, weights.detach(), solve, out)
    return value, out[0]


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


_CrossInputs = tuple[Tensor, Tensor, Tensor, Tensor, Tensor, Tensor, Tensor]


def _pair_cross_inputs(
    covar_module: Any, X: Tensor, Xt: Tensor, obs: PairObservations
) -> _CrossInputs | None:
    """What the cross blocks need, or ``None`` (the kernel is not a plain RBF).

    ``(Z_w, Z_l, Z_t, log_s, inv_scale, X_w, X_l)``: the scaled and shifted
    winner and loser inputs (`batch x m x d`) and test inputs, the log
    outputscale (`batch x 1`), the comparisons' :math:`1/c_k` (`batch x m`) and
    the unscaled winner and loser inputs (for the nugget).
    """
    hyper = _scaled_rbf(covar_module, X)
    if hyper is None or X.requires_grad:
        return None
    ls, s = hyper
    Zw, Zl, shift, Xw, Xl = _scaled_pairs(X, ls, obs)
    Zt = Xt / ls - shift  # the same shift for both sides
    return Zw, Zl, Zt, s.log().unsqueeze(-1), obs.inv_scale, Xw, Xl


def _pair_cross_blocks(
    inputs: _CrossInputs,
    Xt: Tensor,
    nugget: float,
    rows: Tensor | None = None,
    row_factor: Tensor | None = None,
) -> Tensor:
    r"""Rows ``rows`` (all if ``None``) of :math:`\tilde A K(X, X_*)`, `batch x m' x q`.

    Each row is multiplied by ``row_factor`` (`batch x m'`, positive), whose log
    joins the exponent of the kernel blocks, with the outputscale and
    :math:`1/c_k`.
    """
    Zw, Zl, Zt, log_s, inv_scale, Xw, Xl = inputs
    if rows is not None:
        Zw, Zl, Xw, Xl = (t.index_select(-2, rows) for t in (Zw, Zl, Xw, Xl))
        inv_scale = inv_scale.index_select(-1, rows)
    row = inv_scale if row_factor is None else inv_scale * row_factor  # batch x m'
    log_row = log_s + row.log()
    C = _rbf_block_difference(Zw, Zl, Zt, log_row)
    if nugget > 0:
        same_w, same_l = equal_points(Xw, Xt), equal_points(Xl, Xt)  # batch x m' x q
        if bool(same_w.any()) or bool(same_l.any()):  # (none at new test points)
            delta = same_w.to(C) - same_l.to(C)
            C = C + nugget * delta * row.unsqueeze(-1)
    return C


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
    inputs = _pair_cross_inputs(covar_module, X, Xt, obs)
    return None if inputs is None else _pair_cross_blocks(inputs, Xt, nugget)


def fused_posterior_root(
    covar_module: Any,
    X: Tensor,
    Xt: Tensor,
    obs: PairObservations,
    nugget: float,
    state: LaplaceState,
) -> tuple[Tensor, Tensor] | None:
    r""":func:`~prefopt.models.laplace.posterior_root` of :func:`fused_pair_cross`, or ``None``.

    The whitening's right-hand side :math:`S \tilde A K(X, X_*)` comes straight from
    the kernel blocks, :math:`\log s_k` joining their exponents (one `m x q` pass
    and tensor fewer than scaling the cross-covariance), and the mean
    :math:`K(X_*, X) \tilde A^\top \beta` is then that right-hand side times
    :math:`\beta_k / s_k`, plus the plain blocks of the comparisons the mode has
    saturated (:func:`~prefopt.models.laplace.curved_rows`), which the whitening
    leaves out. Where some :math:`s_k = 0` remains on the rows solved (padding,
    or a row flat in one batch member that another one needs), the plain path is
    taken.

    Args:
        covar_module, X, Xt, obs, nugget: As :func:`fused_pair_cross`.
        state: The mode.

    Returns:
        ``(mean, V)`` as :func:`~prefopt.models.laplace.posterior_root`.
    """
    inputs = _pair_cross_inputs(covar_module, X, Xt, obs)
    if inputs is None:
        return None
    s, beta = state.sqrt_lam, state.beta
    lead = torch.broadcast_shapes(Xt.shape[:-2], inputs[0].shape[:-2], s.shape[:-1])
    if s.shape[-1] == 0:  # no comparisons: the prior (mean 0, nothing to whiten)
        zeros = Xt.new_zeros(*lead, 0, Xt.shape[-2])  # lead x 0 x q
        return zeros.sum(-2), zeros
    rows = curved_rows(state, Xt.shape[-2] * lead.numel())
    if rows is not None:
        s, beta = s.index_select(-1, rows), beta.index_select(-1, rows)
    if not bool((s > 0).all()):  # (a kept row can be padding in one batch member)
        return posterior_root(state, _pair_cross_blocks(inputs, Xt, nugget))
    rhs = _pair_cross_blocks(inputs, Xt, nugget, rows, row_factor=s)
    mean = (rhs.mT @ (beta / s).unsqueeze(-1)).squeeze(-1)
    if rows is not None:  # the flat rows' share of the mean, from their plain blocks
        flat = torch.ones(state.sqrt_lam.shape[-1], dtype=torch.bool, device=rows.device)
        flat = flat.index_fill(0, rows, False).nonzero().squeeze(-1)
        C_f = _pair_cross_blocks(inputs, Xt, nugget, flat)
        mean = mean + (C_f.mT @ state.beta.index_select(-1, flat).unsqueeze(-1)).squeeze(-1)
    # the mean's product saved rhs for its gradient where beta / s needs one (a
    # differentiable mode): then rhs must not be overwritten
    saved = torch.is_grad_enabled() and (beta.requires_grad or s.requires_grad)
    return mean, whiten(state, rhs, rows, overwrite_rhs=not saved)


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
