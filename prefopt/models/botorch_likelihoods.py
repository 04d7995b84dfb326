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
fitted hyperparameters).
prefopt's own ``ProbitLikelihood`` / ``LogisticLikelihood`` evaluate the link
exactly, without a clamp.

The clamped probit's gradient is :math:`r(\bar z)` with :math:`\bar z` the clamped
difference and :math:`r` the inverse Mills ratio; the mode solves that gradient's
root, which is the maximum of the log-likelihood extended linearly beyond the
clamp (:meth:`PairwiseProbit.link_terms`). The evidence reads the clamped
log-likelihood :math:`\log\Phi(\bar z)` (``log_p``), as BoTorch's MLL.
"""

from __future__ import annotations

from typing import Any

from torch import Tensor

from prefopt.exceptions import UnsupportedError
from prefopt.models.likelihoods import ComparisonLikelihood, LogisticLikelihood, ProbitLikelihood

__all__ = ["PairwiseLogit", "PairwiseProbit", "as_comparison_likelihood"]

_PROBIT_ZLIM = 3.0  # BoTorch's PairwiseProbitLikelihood._zlim
_LOGIT_LIM = 8.0  # BoTorch's PairwiseLogitLikelihood._logit_lim


class PairwiseProbit(ProbitLikelihood):
    r"""BoTorch's ``PairwiseProbitLikelihood``: probit, noise 1, :math:`|z|` clamped to 3.

    ``clamp_limit`` marks a likelihood whose evidence is BoTorch's formula with the
    clamped ``log_p`` (:class:`~prefopt.models.mll.LaplaceMarginalLogLikelihood`
    evaluates it that way where the clamp is active at the mode).
    """

    name = "pairwise_probit"
    clamp_limit = _PROBIT_ZLIM

    def __init__(self) -> None:
        """Create the likelihood (noise 1, as BoTorch's)."""
        super().__init__(noise=1.0)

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
        zc = z.clamp(-self.clamp_limit, self.clamp_limit)
        log_cdf, mills, curv = super().link_terms(zc)
        return log_cdf + mills * (z - zc), mills, curv

    def curvature_terms(self, z: Tensor) -> tuple[Tensor, Tensor]:
        zc = z.clamp(-self.clamp_limit, self.clamp_limit)
        curv, d_curv = super().curvature_terms(zc)
        return curv, d_curv * (z.abs() < self.clamp_limit).to(z)

    def log_p(self, utility: Tensor, D: Tensor) -> Tensor:
        r"""BoTorch's ``log_p``: :math:`\log\Phi(\bar z)` (`batch x m`)."""
        z, _ = self._pairwise_z(utility, D)
        return ProbitLikelihood.link_terms(self, z.clamp(-self.clamp_limit, self.clamp_limit))[0]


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

    def log_p(self, utility: Tensor, D: Tensor) -> Tensor:
        r"""BoTorch's ``log_p``: :math:`\log\sigma(\bar z)` (`batch x m`)."""
        z, _ = self._pairwise_z(utility, D)
        return self.link_terms(z.clamp(-self.clamp_limit, self.clamp_limit))[0]


def as_comparison_likelihood(likelihood: Any) -> ComparisonLikelihood:
    """The prefopt likelihood of the same meaning as ``likelihood``.

    Args:
        likelihood: ``None`` (BoTorch's link, evaluated exactly:
            ``ProbitLikelihood(noise=1)``), a prefopt
            :class:`~prefopt.models.likelihoods.ComparisonLikelihood` (returned as
            is), or a BoTorch ``PairwiseProbitLikelihood`` /
            ``PairwiseLogitLikelihood``.

    Returns:
        A :class:`~prefopt.models.likelihoods.ComparisonLikelihood`.

    Raises:
        UnsupportedError: For any other object, e.g. a user-defined subclass of
            BoTorch's ``PairwiseLikelihood`` (its link is not known in closed form).
    """
    if likelihood is None:
        return ProbitLikelihood(noise=1.0)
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
