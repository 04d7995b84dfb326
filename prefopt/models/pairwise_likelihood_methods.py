r"""BoTorch's ``PairwiseLikelihood`` methods for prefopt's comparison likelihoods.

BoTorch's ``PairwiseGP`` and ``PairwiseLaplaceMarginalLogLikelihood`` call a
likelihood with the utility at the datapoints and the dense comparison matrix
``D`` (``+1`` at the winner, ``-1`` at the loser of each row). This mixin gives a
:class:`~prefopt.models.likelihoods.ComparisonLikelihood` those methods with
BoTorch's meaning, evaluated with the likelihood's own link and the noise of
answered preferences: :math:`z = D u / s` with :math:`s` the scale of kind 0.
"""

from __future__ import annotations

from torch import Tensor

__all__ = ["PairwiseLikelihoodMethods"]


class PairwiseLikelihoodMethods:
    r"""``p``, ``log_p``, ``negative_log_gradient_sum`` and ``negative_log_hessian_sum``.

    Mixed into :class:`~prefopt.models.likelihoods.ComparisonLikelihood`, which
    supplies ``link_terms`` and ``scale``.
    """

    def _pairwise_z(self, utility: Tensor, D: Tensor) -> tuple[Tensor, Tensor]:
        r"""``(z, s)``: `batch x m` standardized differences and the scale :math:`s`."""
        s = (self.scale_factor * self.noise[0]).to(utility)  # type: ignore[attr-defined]
        z = (D.to(utility) @ utility.unsqueeze(-1)).squeeze(-1) / s
        return z, s

    def log_p(self, utility: Tensor, D: Tensor) -> Tensor:
        r"""Log probability of each comparison.

        Args:
            utility: `batch x n` utilities at the datapoints.
            D: `batch x m x n` comparison matrix.

        Returns:
            `batch x m` :math:`\log g(z)`.
        """
        z, _ = self._pairwise_z(utility, D)
        return self.link_terms(z)[0]  # type: ignore[attr-defined]

    def p(self, utility: Tensor, D: Tensor) -> Tensor:
        r"""Probability of each comparison (`batch x m`); arguments as :meth:`log_p`."""
        return self.log_p(utility, D).exp()

    def negative_log_gradient_sum(self, utility: Tensor, D: Tensor) -> Tensor:
        r"""Gradient of :math:`-\sum_k \log g(z_k)` in the utilities.

        Args:
            utility: `batch x n`; D: `batch x m x n`.

        Returns:
            `batch x n`.
        """
        z, s = self._pairwise_z(utility, D)
        d1 = self.link_terms(z)[1] / s  # type: ignore[attr-defined]
        return -(d1.unsqueeze(-2) @ D.to(utility)).squeeze(-2)

    def negative_log_hessian_sum(self, utility: Tensor, D: Tensor) -> Tensor:
        r"""Hessian of :math:`-\sum_k \log g(z_k)` in the utilities.

        Args:
            utility: `batch x n`; D: `batch x m x n`.

        Returns:
            `batch x n x n` :math:`D^\top \mathrm{diag}(-(\log g)''(z) / s^2) D`.
        """
        z, s = self._pairwise_z(utility, D)
        curv = self.link_terms(z)[2] / (s * s)  # type: ignore[attr-defined]
        Dt = D.to(utility)
        return Dt.transpose(-1, -2) @ (curv.unsqueeze(-1) * Dt)
