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

from gpytorch.likelihoods import Likelihood
from gpytorch.mlls import MarginalLogLikelihood
from torch import Tensor

__all__ = ["LaplaceMarginalLogLikelihood"]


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
            value = value + prior.log_prob(closure(module)).sum()
        return value

    def compute_custom_loss(self) -> Tensor:
        """The loss BoTorch's fitting closures minimize: the negated :meth:`forward`."""
        return -self.forward()
