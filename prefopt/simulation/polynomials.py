r"""Random separable polynomials over the exoskeleton gait box (docs/algorithms.md §3.3).

LineCoSpar's 6-D synthetic study draws ``coefs ~ U(-1, 1)^{6 x 2}`` and uses
:math:`u(x) = \sum_j w_j p(x_j)` with one degree-5 polynomial :math:`p` shared
by all coordinates. Because :math:`u` is separable its extrema over the box are
sums of one-dimensional extrema, found here exactly (the reference used a
single local solve, so its normalized values could leave [0, 1]).

Reference: LineCoSpar (Tucker, Cheng, Novoseller et al., IROS 2020, arXiv
2003.06495; ``myracheng/linecospar:synthetic_fns/poly_buffer_coact_exo.py``).
"""

from __future__ import annotations

import torch
from torch import Tensor

from prefopt.exceptions import InputDataError
from prefopt.simulation.objectives import Objective

__all__ = [
    "EXO_LOWER",
    "EXO_STEPS",
    "EXO_UPPER",
    "SeparablePolynomialObjective",
    "sample_exo_polynomials",
]

_DTYPE = torch.float64

EXO_LOWER = (0.08, 0.85, 0.25, 0.065, 5.5, 10.5)
"""Lower bounds of the exoskeleton gait box used by the polynomial study (§3.3)."""
EXO_UPPER = (0.18, 1.15, 0.30, 0.075, 9.5, 14.5)
"""Upper bounds of the exoskeleton gait box used by the polynomial study (§3.3)."""
EXO_STEPS = (0.01, 0.05, 0.01, 0.0025, 1.0, 1.0)
"""Per-dimension discretization steps of the exoskeleton box (§3.3)."""


def _horner(coefficients: Tensor, t: Tensor) -> Tensor:
    """``sum_k c[..., k] t^k``; ``c`` `... x K` broadcast against ``t`` `... x m`."""
    out = torch.zeros_like(t)
    for k in range(coefficients.shape[-1] - 1, -1, -1):
        out = out * t + coefficients[..., k : k + 1]
    return out


class SeparablePolynomialObjective(Objective):
    r"""Separable polynomial utilities :math:`u(x) = \sum_j w_j p(x_j)`.

    :math:`p(t) = \sum_{k=0}^{K-1} a_k t^k` is shared by all coordinates.
    Because :math:`u` is separable, its maximum over the box is the sum of the
    per-coordinate maxima of :math:`w_j p(t)` over :math:`[l_j, u_j]`, found
    exactly among the interval's end points and the real roots of :math:`p'`
    (eigenvalues of its companion matrix), with a 1025-point grid per
    coordinate as a safeguard for degenerate leading coefficients. The
    minimum is found the same way, so :meth:`normalize` maps the box onto
    :math:`[0, 1]` (unlike the reference's single local solve).

    Args:
        coefficients: `batch_shape x K` polynomial coefficients ``a`` (lowest first).
        weights: `batch_shape x d` per-coordinate weights ``w``.
        bounds: `2 x d` box.
        name: A short name.
    """

    def __init__(
        self,
        coefficients: Tensor,
        weights: Tensor,
        bounds: Tensor,
        *,
        name: str = "poly",
    ) -> None:
        a = torch.as_tensor(coefficients, dtype=_DTYPE)
        w = torch.as_tensor(weights, dtype=_DTYPE)
        bounds = torch.as_tensor(bounds, dtype=_DTYPE)
        if a.dim() < 1 or w.dim() < 1 or a.shape[:-1] != w.shape[:-1]:
            raise InputDataError(
                f"coefficients `batch x K` and weights `batch x d` must share the "
                f"batch "
                f"shape, got {tuple(a.shape)} and {tuple(w.shape)}"
            )
        if bounds.shape != (2, w.shape[-1]):
            raise InputDataError(
                f"bounds must be `2 x {w.shape[-1]}`, got {tuple(bounds.shape)}"
            )
        self.coefficients, self.weights = a, w
        lo_t, lo_v, hi_t, hi_v = self._coordinate_extrema(a, w, bounds)
        super().__init__(
            name=name,
            bounds=bounds,
            optimal_value=hi_v.sum(-1) if a.dim() > 1 else float(hi_v.sum()),
            minimal_value=lo_v.sum(-1) if a.dim() > 1 else float(lo_v.sum()),
            optimizer=hi_t,
            batch_shape=a.shape[:-1],
        )
        self.minimizer = lo_t

    @staticmethod
    def _coordinate_extrema(
        a: Tensor, w: Tensor, bounds: Tensor
    ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """Per-coordinate argmin, min, argmax and max of ``w_j p(t)`` (`batch x d`)."""
        lb, ub = bounds[0], bounds[1]  # d, d
        grid = torch.linspace(0, 1, 1025, dtype=_DTYPE)
        cands = [lb + (ub - lb) * grid.unsqueeze(-1)]  # 1025 x d
        K = a.shape[-1]
        if K >= 3:
            c = a[..., 1:] * torch.arange(1, K, dtype=_DTYPE)  # batch x (K-1): p'
            lead = c[..., -1:]
            ok = lead.abs() > 1e-300
            monic = c[..., :-1] / torch.where(ok, lead, torch.ones_like(lead))
            n = K - 2
            comp = torch.zeros(*a.shape[:-1], n, n, dtype=_DTYPE)  # batch x n x n
            if n > 1:
                comp[..., 1:, :-1] = torch.eye(n - 1, dtype=_DTYPE)
            comp[..., :, -1] = -monic
            roots = torch.linalg.eigvals(comp).real  # batch x n
            roots = torch.where(ok, roots, torch.full_like(roots, float(lb[0])))
            roots = roots.unsqueeze(-2).clamp(
                lb.unsqueeze(-1), ub.unsqueeze(-1)
            )  # b x d x n
            cands_roots = roots.transpose(-1, -2)  # batch x n x d
        else:
            cands_roots = torch.zeros(*a.shape[:-1], 0, w.shape[-1], dtype=_DTYPE)
        grid_c = cands[0].expand(*a.shape[:-1], *cands[0].shape)  # batch x 1025 x d
        t = torch.cat([grid_c, cands_roots], dim=-2).transpose(-1, -2)  # batch x d x M
        vals = w.unsqueeze(-1) * _horner(a.unsqueeze(-2), t)  # batch x d x M
        hi_v, hi_i = vals.max(-1)  # batch x d
        lo_v, lo_i = vals.min(-1)  # batch x d
        hi_t = t.gather(-1, hi_i.unsqueeze(-1)).squeeze(-1)  # batch x d
        lo_t = t.gather(-1, lo_i.unsqueeze(-1)).squeeze(-1)  # batch x d
        return lo_t, lo_v, hi_t, hi_v

    def evaluate(self, X: Tensor) -> Tensor:
        nb = len(self.batch_shape)
        if X.shape[:nb] != self.batch_shape or X.dim() < nb + 1:
            raise InputDataError(
                f"X must be `{tuple(self.batch_shape)} x ... x {self.dim}`, got "
                f"{tuple(X.shape)}"
            )
        extra = (1,) * (X.dim() - nb - 1)
        a = self.coefficients.reshape(*self.batch_shape, *extra, -1)  # b x 1.. x K
        w = self.weights.reshape(*self.batch_shape, *extra, -1)  # b x 1.. x d
        return (w * _horner(a, X)).sum(-1)  # batch_shape x ...


def sample_exo_polynomials(
    num_functions: int, *, generator: torch.Generator | None = None
) -> SeparablePolynomialObjective:
    r"""Random degree-5 separable polynomials over the exoskeleton box (§3.3).

    ``coefs ~ U(-1, 1)^{6 x 2}`` per function, ``a = coefs[:, 0]``,
    ``w = coefs[:, 1]``, :math:`u(x) = \sum_j w_j \sum_k a_k x_j^k` on
    ``EXO_LOWER``..``EXO_UPPER``.

    Returns:
        A batched :class:`SeparablePolynomialObjective` (``batch_shape =
        (num_functions,)``), called on `num_functions x q x 6` points.
    """
    if num_functions < 1:
        raise InputDataError(f"num_functions must be >= 1, got {num_functions}")
    coefs = 2 * torch.rand(num_functions, 6, 2, dtype=_DTYPE, generator=generator) - 1
    bounds = torch.tensor([EXO_LOWER, EXO_UPPER], dtype=_DTYPE)
    return SeparablePolynomialObjective(
        coefs[..., 0], coefs[..., 1], bounds, name="exo_polynomial"
    )
