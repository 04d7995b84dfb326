r"""BoTorch's pairwise likelihood objects, read as prefopt comparison likelihoods.

BoTorch's ``PairwiseGP`` takes a ``PairwiseLikelihood``; its two concrete classes
define the comparison model

- ``PairwiseProbitLikelihood``: :math:`P(w \succ l) = \Phi((f_w - f_l) / \sqrt 2)`,
- ``PairwiseLogitLikelihood``: :math:`P(w \succ l) = \sigma(f_w - f_l)`,

and evaluate them with a clamp: the probit likelihood clamps the standardized
difference to :math:`|z| \le 3` in its probability, gradient and Hessian, the
logit one clamps the difference to :math:`|z| \le 8` in its probability only.
:func:`as_comparison_likelihood` translates them into :class:`PairwiseProbit`
and :class:`PairwiseLogit`, which reproduce those clamps, so that
``PreferenceGP(X, comps, likelihood=PairwiseProbitLikelihood())`` is exactly
``PairwiseGP``'s model: the same mode, posterior and evidence (and so the same
fitted hyperparameters). ``PairwiseProbit()`` is also ``PreferenceGP``'s default
(``likelihood=None``), as ``PairwiseProbitLikelihood()`` is ``PairwiseGP``'s.
prefopt's own ``ProbitLikelihood`` / ``LogisticLikelihood`` evaluate the link
exactly, without a clamp.

The clamped probit's gradient is :math:`r(\bar z)` with :math:`\bar z` the clamped
difference and :math:`r` the inverse Mills ratio; the mode solves that gradient's
root, which is the maximum of the log-likelihood extended linearly beyond the
clamp (:meth:`PairwiseProbit.link_terms`); Newton iterates with that extension's
curvature (0 beyond the clamp, :meth:`PairwiseProbit.mode_terms`), the posterior
uses BoTorch's Hessian (the curvature of :math:`\log\Phi` at :math:`\bar z`). The
evidence reads the clamped log-likelihood :math:`\log\Phi(\bar z)` (``log_p``)
and is differentiated as ``PairwiseGP``'s (two Newton steps in the utilities
from the detached mode), :meth:`PairwiseProbit.saturation` telling
:func:`~prefopt.models.laplace.evidence_gradient` where that differs from the
Laplace evidence of the extended link.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor

from prefopt.exceptions import UnsupportedError
from prefopt.models.likelihoods import ComparisonLikelihood, LogisticLikelihood, ProbitLikelihood

__all__ = ["PairwiseLogit", "PairwiseProbit", "as_comparison_likelihood"]

_PROBIT_ZLIM = 3.0  # BoTorch's PairwiseProbitLikelihood._zlim
_LOGIT_LIM = 8.0  # BoTorch's PairwiseLogitLikelihood._logit_lim


class PairwiseProbit(ProbitLikelihood):
    r"""BoTorch's ``PairwiseProbitLikelihood``: probit, noise 1, :math:`|z|` clamped to 3.

    ``PreferenceGP``'s default likelihood. ``clamp_limit`` is the clamp;
    :meth:`saturation` marks the rows beyond it, where the evidence follows
    ``PairwiseGP``'s formula with the clamped :meth:`log_p`.
    """

    name = "pairwise_probit"
    clamp_limit = _PROBIT_ZLIM

    def __init__(self) -> None:
        """Create the likelihood (noise 1, as BoTorch's)."""
        super().__init__(noise=1.0)

    def _clamped(self, z: Tensor) -> Tensor:
        return z.clamp(-self.clamp_limit, self.clamp_limit)

    def link_terms(self, z: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        r"""Terms at the clamped :math:`\bar z`; the log extended linearly beyond it.

        Args:
            z: `batch_shape x m` standardized differences.

        Returns:
            ``(G(z), r(\bar z), c(\bar z))`` with :math:`G` equal to
            :math:`\log\Phi` on :math:`|z| \le 3` and continued with slope
            :math:`r(\pm 3)` (so that its gradient is BoTorch's), and the curvature
            :math:`c` of :math:`\log\Phi` at :math:`\bar z` (BoTorch's Hessian).
        """
        zc = self._clamped(z)
        log_cdf, mills, curv = super().link_terms(zc)
        return log_cdf + mills * (z - zc), mills, curv

    def mode_terms(self, z: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        r""":meth:`link_terms` with the curvature of :math:`G`: 0 beyond the clamp."""
        log_g, mills, curv = self.link_terms(z)
        return log_g, mills, curv * (z.abs() <= self.clamp_limit).to(curv)

    def curvature_terms(self, z: Tensor) -> tuple[Tensor, Tensor]:
        curv, d_curv = super().curvature_terms(self._clamped(z))
        return curv, d_curv * (z.abs() < self.clamp_limit).to(z)

    def evidence_log_link(self, z: Tensor) -> Tensor:
        r""":math:`\log\Phi(\bar z)`, BoTorch's clamped log-likelihood (`batch_shape x m`)."""
        return ProbitLikelihood.link_terms(self, self._clamped(z))[0]

    def saturation(self, z: Tensor) -> tuple[Tensor, Tensor]:
        r"""Rows beyond the clamp and BoTorch's curvature :math:`c(\pm 3)` on them."""
        flat = z.abs() > self.clamp_limit
        curv = super().link_terms(self._clamped(z))[2]
        return flat, torch.where(flat, curv, torch.zeros_like(curv))

    def log_p(self, utility: Tensor, D: Tensor) -> Tensor:
        r"""BoTorch's ``log_p``: :math:`\log\Phi(\bar z)` (`batch x m`)."""
        z, _ = self._pairwise_z(utility, D)
        return self.evidence_log_link(z)


class PairwiseLogit(LogisticLikelihood):
    r"""BoTorch's ``PairwiseLogitLikelihood``: logistic, noise 1, ``log_p`` clamped at 8.

    Its gradient and Hessian (so the mode and the posterior) are exact; only the
    evidence reads the clamped log-likelihood, as BoTorch's.
    """

    name = "pairwise_logit"
    clamp_limit = _LOGIT_LIM

    def __init__(self) -> None:
        """Create the likelihood (noise 1, as BoTorch's)."""
        super().__init__(noise=1.0)

    def evidence_log_link(self, z: Tensor) -> Tensor:
        r""":math:`\log\sigma(\bar z)`, BoTorch's clamped log-likelihood (`batch_shape x m`)."""
        return LogisticLikelihood.link_terms(self, z.clamp(-self.clamp_limit, self.clamp_limit))[0]

    def saturation(self, z: Tensor) -> tuple[Tensor, Tensor]:
        """Rows beyond the clamp of ``log_p``; the curvature is exact (no excess)."""
        return z.abs() > self.clamp_limit, torch.zeros_like(z)

    def log_p(self, utility: Tensor, D: Tensor) -> Tensor:
        r"""BoTorch's ``log_p``: :math:`\log\sigma(\bar z)` (`batch x m`)."""
        z, _ = self._pairwise_z(utility, D)
        return self.evidence_log_link(z)


def as_comparison_likelihood(likelihood: Any) -> ComparisonLikelihood:
    """The prefopt likelihood of the same meaning as ``likelihood``.

    Args:
        likelihood: ``None`` (``PairwiseGP``'s default, BoTorch's clamped probit:
            :class:`PairwiseProbit`), a prefopt
            :class:`~prefopt.models.likelihoods.ComparisonLikelihood` (returned as
            is, e.g. ``ProbitLikelihood(noise=1)`` for the same link evaluated
            exactly), or a BoTorch ``PairwiseProbitLikelihood`` /
            ``PairwiseLogitLikelihood``.

    Returns:
        A :class:`~prefopt.models.likelihoods.ComparisonLikelihood`.

    Raises:
        UnsupportedError: For any other object, e.g. a user-defined subclass of
            BoTorch's ``PairwiseLikelihood`` (its link is not known in closed form).
    """
    if likelihood is None:
        return PairwiseProbit()
    if isinstance(likelihood, ComparisonLikelihood):
        return likelihood
    from botorch.models.likelihoods.pairwise import (
        PairwiseLogitLikelihood,
        PairwiseProbitLikelihood,
    )

    if type(likelihood) is PairwiseProbitLikelihood:
        return PairwiseProbit()
    if type(likelihood) is PairwiseLogitLikelihood:
        return PairwiseLogit()
    raise UnsupportedError(
        "likelihood must be a prefopt ComparisonLikelihood (ProbitLikelihood, "
        "LogisticLikelihood, ...) or BoTorch's PairwiseProbitLikelihood or "
        f"PairwiseLogitLikelihood, got {type(likelihood).__name__}"
    )
