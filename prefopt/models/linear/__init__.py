r"""Bayesian linear utilities :math:`u(x) = \phi(x)^\top r` (DPS credit assignment).

- :mod:`prefopt.models.linear.posterior`: the batched Gaussian posteriors over
  the weights :math:`r` (:class:`LinearPosterior`; closed-form regression,
  Laplace logistic or probit regression of comparison rows, GP-regression credit).
- :mod:`prefopt.models.linear.utility`: the same posteriors as BoTorch models over
  datapoints and comparisons (:class:`BayesianLinearRegressionUtility`,
  :class:`BayesianLogisticUtility`, :class:`GPRegressionCreditUtility`), usable
  with BoTorch's acquisition functions and prefopt's query strategies.
"""

from __future__ import annotations

from prefopt.models.linear.posterior import (
    LinearPosterior,
    bayesian_linear_regression,
    bayesian_logistic_regression,
    gp_regression_credit,
)
from prefopt.models.linear.utility import (
    BayesianLinearRegressionUtility,
    BayesianLinearUtility,
    BayesianLogisticUtility,
    GPRegressionCreditUtility,
)

__all__ = [
    "BayesianLinearRegressionUtility",
    "BayesianLinearUtility",
    "BayesianLogisticUtility",
    "GPRegressionCreditUtility",
    "LinearPosterior",
    "bayesian_linear_regression",
    "bayesian_logistic_regression",
    "gp_regression_credit",
]
