r"""Comparison likelihoods: probit and logistic links with a noise per comparison kind.

An observation is a row :math:`a_k` over the latent values :math:`f` (for a pair,
:math:`+1` at the winner and :math:`-1` at the loser) and has likelihood
:math:`g(z_k)` with :math:`z_k = a_k^\top f / s_k`.

- :class:`ProbitLikelihood`: :math:`g = \Phi`, :math:`s = \sqrt{2}\,c` (the
  Chu-Ghahramani / CoSpar convention of two independent :math:`N(0, c^2)`
  noises; BoTorch's ``PairwiseGP`` link is ``ProbitLikelihood(noise=1)``);
  ``sqrt2=False`` gives :math:`s = c` (POLAR's 'gaussian' link).
- :class:`LogisticLikelihood`: :math:`g = \sigma`, :math:`s = c` (LineCoSpar, DPS).

The noise :math:`c` is a fixed buffer per :class:`~prefopt.data.ComparisonKind`,
so coactive suggestions can be noisier than answered preferences. It is not a
hyperparameter to fit: with a learned outputscale it is not identifiable.

Everything is computed in log space (``log_ndtr``, ``logsigmoid``); ``z`` is
never clamped.

.. [Chu2005preference] W. Chu and Z. Ghahramani. Preference learning with
   Gaussian processes. ICML 2005.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor
from torch.nn import Module

from prefopt.data import NUM_KINDS
from prefopt.exceptions import InputDataError
from prefopt.models.pairwise_likelihood_methods import PairwiseLikelihoodMethods

__all__ = ["ComparisonLikelihood", "LogisticLikelihood", "ProbitLikelihood"]

_LOG_SQRT_2PI = 0.5 * math.log(2.0 * math.pi)


class ComparisonLikelihood(PairwiseLikelihoodMethods, Module):
    r"""Base class: a link :math:`g` and a noise :math:`c` per comparison kind.

    Subclasses implement :meth:`link_terms`.
    """

    name: str = "base"
    scale_factor: float = 1.0
    noise: Tensor

    def __init__(self, noise: float = 1.0, coactive_noise: float | None = None) -> None:
        r"""Create the likelihood.

        Args:
            noise: The noise :math:`c > 0` of answered preferences.
            coactive_noise: The noise of coactive suggestions (default: ``noise``).
        """
        super().__init__()
        values = [noise, noise if coactive_noise is None else coactive_noise]
        for v in values:
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise InputDataError(f"noise must be a positive finite float, got {v!r}")
        assert len(values) == NUM_KINDS
        self.register_buffer("noise", torch.tensor(values, dtype=torch.float64))

    def scale(self, kinds: Tensor) -> Tensor:
        r"""The scale :math:`s_k` of each observation.

        Args:
            kinds: `batch_shape x m` long kinds.

        Returns:
            `batch_shape x m` scales (dtype of the ``noise`` buffer).
        """
        return self.scale_factor * self.noise[kinds]

    def link_terms(self, z: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        r"""Log-link and its derivatives at ``z``.

        Args:
            z: `batch_shape x m` standardized differences.

        Returns:
            ``(log g(z), d/dz log g(z), -d^2/dz^2 log g(z))``, each like ``z``;
            the last is non-negative (log-concave links).
        """
        raise NotImplementedError

    def mode_terms(self, z: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        r"""The terms the Newton solve of the mode iterates with (`batch_shape x m` each).

        As :meth:`link_terms`, whose curvature is the derivative of its slope for
        an exact link. A link whose posterior curvature is not that derivative
        (:class:`~prefopt.models.botorch_likelihoods.PairwiseProbit`) gives the
        derivative here, so that Newton converges quadratically to the same mode.
        """
        return self.link_terms(z)

    def evidence_log_link(self, z: Tensor) -> Tensor:
        r"""The log-likelihood the Laplace evidence reads at the mode (`batch_shape x m`).

        :math:`\log g(z)` (:meth:`link_terms`) unless a subclass clamps it.
        """
        return self.link_terms(z)[0]

    def saturation(self, z: Tensor) -> tuple[Tensor, Tensor] | None:
        r"""Where the evidence of a clamped link departs from the Laplace evidence.

        ``None`` for an exact link. A clamped link
        (:mod:`prefopt.models.botorch_likelihoods`) returns ``(flat, excess)``,
        each `batch_shape x m`: the rows where :meth:`evidence_log_link` is flat
        while the slope of the mode's equation is not, and the posterior
        curvature in excess of the derivative of that slope
        (:meth:`link_terms` minus :meth:`mode_terms` curvature). The evidence
        and its gradient then follow ``PairwiseGP``'s computation
        (:func:`~prefopt.models.laplace.evidence_gradient`).
        """
        return None

    def curvature_derivative(self, z: Tensor) -> Tensor:
        r"""Derivative of the curvature :math:`-\frac{d^2}{dz^2} \log g(z)` (evidence gradients)."""
        return self.curvature_terms(z)[1]

    def curvature_terms(self, z: Tensor) -> tuple[Tensor, Tensor]:
        r"""The curvature :math:`-\frac{d^2}{dz^2} \log g(z)` and its derivative, together."""
        raise NotImplementedError

    def probability(self, z: Tensor) -> Tensor:
        """:math:`g(z)`, the probability that the first item wins."""
        return self.link_terms(z)[0].exp()

    def extra_repr(self) -> str:
        return f"noise={self.noise.tolist()}"


class ProbitLikelihood(ComparisonLikelihood):
    r"""Probit link :math:`P(w \succ l) = \Phi((f_w - f_l) / (\sqrt{2} c))`."""

    name = "probit"

    def __init__(
        self, noise: float = 1.0, coactive_noise: float | None = None, sqrt2: bool = True
    ) -> None:
        r"""Create the likelihood.

        Args:
            noise: The noise :math:`c` of answered preferences.
            coactive_noise: The noise of coactive suggestions (default: ``noise``).
            sqrt2: Scale by :math:`\sqrt 2 c` (CoSpar) rather than :math:`c`.
        """
        super().__init__(noise, coactive_noise)
        self.sqrt2 = sqrt2
        self.scale_factor = math.sqrt(2.0) if sqrt2 else 1.0

    def link_terms(self, z: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        log_cdf = torch.special.log_ndtr(z)
        # inverse Mills ratio phi(z) / Phi(z), stable for very negative z
        mills = torch.exp(-0.5 * z * z - _LOG_SQRT_2PI - log_cdf)
        # -d2/dz2 log Phi = r (z + r), mathematically in (0, 1)
        curv = (mills * (z + mills)).clamp(0.0, 1.0)
        return log_cdf, mills, curv

    def curvature_terms(self, z: Tensor) -> tuple[Tensor, Tensor]:
        _, r, curv = self.link_terms(z)
        return curv, -curv * (z + r) + r * (1.0 - curv)  # r' = -curv


class LogisticLikelihood(ComparisonLikelihood):
    r"""Logistic link :math:`P(w \succ l) = \sigma((f_w - f_l) / c)`."""

    name = "logistic"

    def link_terms(self, z: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        log_cdf = torch.nn.functional.logsigmoid(z)
        p_neg = torch.sigmoid(-z)
        return log_cdf, p_neg, torch.sigmoid(z) * p_neg

    def curvature_terms(self, z: Tensor) -> tuple[Tensor, Tensor]:
        p, q = torch.sigmoid(z), torch.sigmoid(-z)
        curv = p * q
        return curv, curv * (q - p)
