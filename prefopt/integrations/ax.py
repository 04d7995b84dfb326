r"""``PreferenceGP`` in Ax's modular BoTorch generator.

Ax builds a surrogate from ``Surrogate(botorch_model_class=..., mll_class=...)``
(or ``ModelConfig``), constructs the model through ``construct_inputs`` from a
BoTorch ``RankingDataset`` and fits it with ``fit_botorch_model``, a dispatcher on
the model's class that knows ``GPyTorchModel`` and ``PairwiseGP``. Importing this
module registers :func:`fit_preference_gp` there for
:class:`~prefopt.models.PreferenceGP`, so both of Ax's preference workflows,
preferential BO (a ``pairwise_pref_query`` objective, 2-arm batch trials) and
preference exploration (BOPE: a preference model of the outcomes used through
``LearnedObjective``), run with ``PreferenceGP`` as they do with ``PairwiseGP``.

``PreferenceGP.construct_inputs`` imports this module when Ax is loaded, so an
explicit import is not needed; it is harmless. prefopt's core never imports Ax
(the optional ``ax`` extra installs it).

Example:
    >>> from ax.generators.torch.botorch_modular.surrogate import ModelConfig
    >>> from prefopt.models import LaplaceMarginalLogLikelihood, PreferenceGP
    >>> config = ModelConfig(
    ...     botorch_model_class=PreferenceGP, mll_class=LaplaceMarginalLogLikelihood
    ... )
"""

from __future__ import annotations

from typing import Any

from ax.generators.torch.botorch_modular.utils import fit_botorch_model
from botorch.fit import fit_gpytorch_mll
from gpytorch.mlls import ExactMarginalLogLikelihood

from prefopt.models.mll import LaplaceMarginalLogLikelihood
from prefopt.models.preference_gp import PreferenceGP

__all__ = ["fit_preference_gp"]


@fit_botorch_model.register(PreferenceGP)
def fit_preference_gp(
    model: PreferenceGP,
    mll_class: type[Any],
    mll_options: dict[str, Any] | None = None,
) -> None:
    """Fit a ``PreferenceGP``'s hyperparameters for Ax (``fit_botorch_model``).

    Args:
        model: The model Ax built.
        mll_class: ``LaplaceMarginalLogLikelihood`` or BoTorch's
            ``PairwiseLaplaceMarginalLogLikelihood`` (read as it). Ax's default for
            any class other than ``PairwiseGP``, ``ExactMarginalLogLikelihood``,
            needs Gaussian observations; it is replaced by the Laplace evidence,
            the only marginal likelihood of comparisons here.
        mll_options: Keyword arguments of the MLL.
    """
    if mll_class is ExactMarginalLogLikelihood:
        mll_class = LaplaceMarginalLogLikelihood
    mll = mll_class(likelihood=model.likelihood, model=model, **(mll_options or {}))
    fit_gpytorch_mll(mll)
