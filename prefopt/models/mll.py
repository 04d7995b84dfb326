r"""Laplace marginal log likelihood for hyperparameter fitting with BoTorch.

``fit_gpytorch_mll(LaplaceMarginalLogLikelihood(model))`` maximizes the Laplace
evidence plus the log prior densities of the hyperparameters (type-II MAP). The
value is **summed** over comparisons and over the model's batch (as BoTorch's
``PairwiseLaplaceMarginalLogLikelihood``), so batched models with independent
hyperparameters are fitted in one optimizer run.

Each evaluation warm-starts Newton from the previous mode and differentiates
through one Newton step at the mode (implicit function theorem), so a closure
evaluation costs a few ``m x m`` Cholesky factorizations.
"""

from __future__ import annotations

from typing import Any

import torch
from gpytorch.likelihoods import Likelihood
from gpytorch.mlls import MarginalLogLikelihood
from gpytorch.priors import GammaPrior
from torch import Tensor

__all__ = ["LaplaceMarginalLogLikelihood"]


def _log_prior(prior: Any, x: Tensor) -> Tensor:
    r"""``prior.log_prob(x)``; a Gamma prior's density directly.

    :math:`\alpha \log\beta + (\alpha - 1)\log x - \beta x - \log\Gamma(\alpha)`
    in five operations instead of ``torch.distributions.Gamma.log_prob``'s
    broadcasting and checks, which cost as much as the rest of an evidence
    evaluation's bookkeeping (tested equal in ``tests/models/test_mll.py``).
    """
    if type(prior) is GammaPrior and getattr(prior, "transform", None) is None:
        a, b = prior.concentration, prior.rate
        return torch.xlogy(a, b) + torch.xlogy(a - 1.0, x) - b * x - torch.lgamma(a)
    return prior.log_prob(x)


class _NullLikelihood(Likelihood):
    """Placeholder: the comparison likelihood lives on the model."""

    def forward(self, *args: Any, **kwargs: Any) -> Any:  # pragma: no cover
        raise NotImplementedError


class LaplaceMarginalLogLikelihood(MarginalLogLikelihood):
    r"""Laplace evidence :math:`\log q(y \mid \theta) + \log p(\theta)` of a model.

    Works with any model that has ``log_marginal_likelihood()`` returning a
    `batch_shape` tensor (:class:`~prefopt.models.preference_gp.PreferenceGP`).
    """

    def __init__(self, model: Any, likelihood: Likelihood | None = None) -> None:
        """Create the MLL.

        Args:
            model: The model whose hyperparameters are fitted.
            likelihood: Ignored (kept for the gpytorch signature).
        """
        super().__init__(likelihood or _NullLikelihood(), model)

    def forward(self, function_dist: Any = None, target: Any = None, **kwargs: Any) -> Tensor:
        """Evidence plus log priors, summed over the model's batch (a scalar)."""
        value = self.model.log_marginal_likelihood().sum()
        for _, module, prior, closure, _ in self.model.named_priors():
            value = value + _log_prior(prior, closure(module)).sum()
        return value

    def compute_custom_loss(self) -> Tensor:
        """The loss BoTorch's fitting closures minimize: the negated :meth:`forward`."""
        return -self.forward()
