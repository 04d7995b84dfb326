r"""Utility models with posteriors, as BoTorch models.

- :class:`PreferenceGP`: Laplace preference GP (CoSpar, LineCoSpar, BoTorch use).
- :class:`LaplaceMarginalLogLikelihood`: for ``fit_gpytorch_mll``.
- Likelihoods: :class:`ProbitLikelihood`, :class:`LogisticLikelihood`.
- :mod:`prefopt.models.laplace`: the pure batched Laplace kernels.
- :mod:`prefopt.models.presets`: the reference hyperparameters.
"""

from __future__ import annotations

from prefopt.models.likelihoods import (
    ComparisonLikelihood,
    LogisticLikelihood,
    ProbitLikelihood,
)
from prefopt.models.mll import LaplaceMarginalLogLikelihood
from prefopt.models.preference_gp import PreferenceGP, default_covar_module

__all__ = [
    "ComparisonLikelihood",
    "LaplaceMarginalLogLikelihood",
    "LogisticLikelihood",
    "PreferenceGP",
    "ProbitLikelihood",
    "default_covar_module",
]
