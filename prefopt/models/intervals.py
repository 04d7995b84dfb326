r"""Interval likelihoods: the probability that a noisy latent value falls in an interval.

:math:`P(z) = G(\rho (z - l)) - G(\rho (z - u))` for :math:`l < u` (either may be
infinite), with :math:`G = \Phi` or :math:`\sigma`: a log-concave density integrated
over an interval, so :math:`\log P` is concave in :math:`z` (Prékopa). These are
the kernels of :class:`~prefopt.models.ordinal.AnswerLikelihood` (ties, graded
answers, ordinal labels), evaluated in log space.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from prefopt.models.likelihoods import ComparisonLikelihood

__all__ = ["RowLink", "interval_terms"]

_LOG_SQRT_2PI = 0.5 * math.log(2.0 * math.pi)

_REACH = 1e6


def _log_cdf(x: Tensor, family: str) -> Tensor:
    return torch.special.log_ndtr(x) if family == "probit" else torch.nn.functional.logsigmoid(x)


def _log_pdf(x: Tensor, family: str) -> Tensor:
    if family == "probit":
        return -0.5 * x * x - _LOG_SQRT_2PI
    return torch.nn.functional.logsigmoid(x) + torch.nn.functional.logsigmoid(-x)


def _h1(x: Tensor, family: str) -> Tensor:
    """:math:`g'(x) / g(x)`."""
    return -x if family == "probit" else -torch.tanh(0.5 * x)


def _h2(x: Tensor, family: str) -> Tensor:
    """:math:`g''(x) / g(x)`."""
    if family == "probit":
        return x * x - 1.0
    return torch.tanh(0.5 * x).square() - 2.0 * torch.sigmoid(x) * torch.sigmoid(-x)


def _log1mexp(x: Tensor) -> Tensor:
    r""":math:`\log(1 - e^x)` for :math:`x \le 0` (Mächler's two branches)."""
    x = x.clamp(max=0.0)
    return torch.where(x > -math.log(2.0), torch.log(-torch.expm1(x)), torch.log1p(-torch.exp(x)))


def interval_terms(
    z: Tensor, lower: Tensor, upper: Tensor, rho: Tensor, family: str
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    r"""Log-probability of a finite interval and its derivatives in :math:`z`.

    :math:`P(z) = G(a) - G(b)` with :math:`a = \rho (z - l)`, :math:`b = \rho (z - u)`,
    :math:`l < u` finite.

    Args:
        z: `batch x m` standardized values; lower, upper, rho: broadcastable to it.
        family: ``"probit"`` (:math:`G = \Phi`) or ``"logistic"`` (:math:`G = \sigma`).

    Returns:
        ``(log P, d log P / dz, -d^2 log P / dz^2, d/dz (-d^2 log P / dz^2))``.
    """
    # beyond 1e6 scaled units the tails are e^{-5e11}: evaluated there, so that no
    # difference of two such exponents loses every digit
    reach = _REACH / rho
    z = torch.maximum(torch.minimum(z, upper + reach), lower - reach)
    a, b = rho * (z - lower), rho * (z - upper)  # a > b
    flip = (a + b) > 0  # both in the upper tail: P = G(-b) - G(-a)
    hi, lo = torch.where(flip, -b, a), torch.where(flip, -a, b)
    log_hi = _log_cdf(hi, family)
    log_p = log_hi + _log1mexp(_log_cdf(lo, family) - log_hi)
    ra = rho * torch.exp(_log_pdf(a, family) - log_p)  # rho g(a) / P
    rb = rho * torch.exp(_log_pdf(b, family) - log_p)
    r1 = ra - rb
    q2 = rho * (_h1(a, family) * ra - _h1(b, family) * rb)  # P'' / P
    q3 = rho * rho * (_h2(a, family) * ra - _h2(b, family) * rb)  # P''' / P
    curv = (r1 * r1 - q2).clamp_min(0.0)
    if family == "probit":  # the variance of a truncated normal is below the normal's
        curv = torch.minimum(curv, rho * rho)
    d_curv = -2.0 * r1 * curv - q3 + q2 * r1
    return log_p, r1, curv, d_curv


class RowLink(ComparisonLikelihood):
    r"""The likelihood of given rows: each row's interval :math:`(l_k, u_k)` and slope.

    Made by :meth:`AnswerLikelihood.bind`; it is what the Laplace solver calls
    (:meth:`link_terms`, :meth:`curvature_terms` on `batch x m` values). Rows of
    one-sided intervals use the strict link's own formulas (so a zero band gives
    exactly the strict model); rows that carry no information (ties under a zero
    band) return zeros, which acts as a weight of 0.
    """

    def __init__(
        self,
        base: ComparisonLikelihood,
        lower: Tensor,
        upper: Tensor,
        rho: Tensor,
        active: Tensor,
    ) -> None:
        r"""Create the bound link.

        Args:
            base: The strict link (its ``link_terms`` serve one-sided rows).
            lower: `batch x m` interval lower ends in :math:`z` units (may be ``-inf``).
            upper: `batch x m` upper ends (may be ``inf``), ``> lower``.
            rho: `batch x m` slopes :math:`\rho > 0` (1 for pairs, :math:`1/c_o` for labels).
            active: `batch x m` bool, rows that carry information.
        """
        super().__init__()
        self.base, self.family = base, base.name
        self.active = active
        low_inf, up_inf = torch.isinf(lower), torch.isinf(upper)
        self.one_sided = (low_inf | up_inf) & active
        # one-sided rows: P = G(sign rho (z - edge))
        self.sign = torch.where(up_inf, 1.0, -1.0).to(rho)
        self.edge = torch.where(up_inf, lower, upper)
        self.edge = torch.where(torch.isinf(self.edge), 0.0, self.edge)
        # two-sided rows, with finite stand-ins elsewhere (no inf in any branch)
        self.two_sided = ~(low_inf | up_inf) & active
        self.lower = torch.where(self.two_sided, lower, -1.0)
        self.upper = torch.where(self.two_sided, upper, 1.0)
        self.rho = rho

    def _one_sided(self, z: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        s, rho = self.sign, self.rho
        x = s * rho * (z - self.edge)
        log_g, r, curv = self.base.link_terms(x)
        d_curv_x = self.base.curvature_terms(x)[1]
        return log_g, s * rho * r, rho * rho * curv, s * rho**3 * d_curv_x

    def _all_terms(self, z: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        one = self._one_sided(z)
        two = interval_terms(z, self.lower, self.upper, self.rho, self.family)
        zero = torch.zeros((), dtype=z.dtype, device=z.device)
        out = []
        for o, t in zip(one, two):
            v = torch.where(self.two_sided, t, o)
            out.append(torch.where(self.active, v, zero))
        return out[0], out[1], out[2], out[3]

    def link_terms(self, z: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        if not bool(self.two_sided.any()):  # strict rows only: the base link's cost
            log_g, g1, g2 = self._one_sided(z)[:3]
            zero = torch.zeros((), dtype=z.dtype, device=z.device)
            return tuple(torch.where(self.active, t, zero) for t in (log_g, g1, g2))  # type: ignore[return-value]
        log_p, g1, g2, _ = self._all_terms(z)
        return log_p, g1, g2

    def curvature_terms(self, z: Tensor) -> tuple[Tensor, Tensor]:
        _, _, curv, d_curv = self._all_terms(z)
        return curv, d_curv
