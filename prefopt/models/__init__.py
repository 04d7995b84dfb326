r"""Utility models with posteriors, as BoTorch models.

- :class:`PreferenceGP`: Laplace preference GP (CoSpar, LineCoSpar, BoTorch use).
- :class:`AnswerGP`: the same Laplace GP over strict, tied, graded and ordinal-label
  answers, with its :class:`AnswerLikelihood` (ordered probit / Rao-Kupper rows).
- :class:`LaplaceMarginalLogLikelihood`: for ``fit_gpytorch_mll``.
- Bayesian linear utilities (DPS credit assignment): :class:`BayesianLinearRegressionUtility`,
  :class:`BayesianLogisticUtility`, :class:`GPRegressionCreditUtility` and their kernels.
- Likelihoods: :class:`ProbitLikelihood`, :class:`LogisticLikelihood` (exact links);
  the default is BoTorch ``PairwiseGP``'s clamped probit
  (:class:`~prefopt.models.botorch_likelihoods.PairwiseProbit`).
- Kernels: :func:`default_covar_module` (BoTorch ``PairwiseGP``'s, the default),
  :func:`prefopt_kernel` (the recommended option, with the exact
  ``ProbitLikelihood()``), :class:`KroneckerDeltaKernel` (the lengthscale-0 kernel
  of the DPS presets).
- :mod:`prefopt.models.laplace`: the pure batched Laplace kernels.
- :mod:`prefopt.models.rbf_gram`: the fused pair Gram / cross-covariance of the
  default ``ScaleKernel(RBFKernel)`` with analytic hyperparameter gradients.
- :mod:`prefopt.models.posterior_covariance`: the lazy Laplace posterior covariance.
- :mod:`prefopt.models.presets`: the reference hyperparameters.
"""

from __future__ import annotations

from prefopt.models.answer_gp import AnswerGP
from prefopt.models.kernels import KroneckerDeltaKernel, prefopt_kernel
from prefopt.models.likelihoods import (
    ComparisonLikelihood,
    LogisticLikelihood,
    ProbitLikelihood,
)
from prefopt.models.linear import (
    BayesianLinearRegressionUtility,
    BayesianLinearUtility,
    BayesianLogisticUtility,
    GPRegressionCreditUtility,
    LinearPosterior,
    bayesian_linear_regression,
    bayesian_logistic_regression,
    gp_regression_credit,
)
from prefopt.models.mll import LaplaceMarginalLogLikelihood
from prefopt.models.ordinal import AnswerLikelihood
from prefopt.models.preference_gp import PreferenceGP, default_covar_module

__all__ = [
    "AnswerGP",
    "AnswerLikelihood",
    "BayesianLinearRegressionUtility",
    "BayesianLinearUtility",
    "BayesianLogisticUtility",
    "ComparisonLikelihood",
    "GPRegressionCreditUtility",
    "KroneckerDeltaKernel",
    "LaplaceMarginalLogLikelihood",
    "LinearPosterior",
    "LogisticLikelihood",
    "PreferenceGP",
    "ProbitLikelihood",
    "bayesian_linear_regression",
    "bayesian_logistic_regression",
    "default_covar_module",
    "gp_regression_credit",
    "prefopt_kernel",
]
