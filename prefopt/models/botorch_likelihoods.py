r"""BoTorch's pairwise likelihood objects, read as prefopt comparison likelihoods.

BoTorch's ``PairwiseGP`` takes a ``PairwiseLikelihood``; its two concrete classes
define the comparison model

- ``PairwiseProbitLikelihood``: :math:`P(w \succ l) = \Phi((f_w - f_l) / \sqrt 2)`,
- ``PairwiseLogitLikelihood``: :math:`P(w \succ l) = \sigma(f_w - f_l)`,

i.e. prefopt's ``ProbitLikelihood(noise=1)`` and ``LogisticLikelihood(noise=1)``.
:func:`as_comparison_likelihood` makes that translation, so
``PreferenceGP(X, comps, likelihood=PairwiseLogitLikelihood())`` is the model
BoTorch means. One difference of numerics, not of model: BoTorch clamps the
standardized difference to ``[-3, 3]`` (probit) or ``[-8, 8]`` (logit) inside
its gradient and Hessian, which makes its mode differ from the exact one when
some comparison's difference is that large at the mode; prefopt evaluates the
link in log space without a clamp.
"""

from __future__ import annotations

from typing import Any

from prefopt.exceptions import UnsupportedError
from prefopt.models.likelihoods import ComparisonLikelihood, LogisticLikelihood, ProbitLikelihood

__all__ = ["as_comparison_likelihood"]


def as_comparison_likelihood(likelihood: Any) -> ComparisonLikelihood:
    """The prefopt likelihood of the same meaning as ``likelihood``.

    Args:
        likelihood: ``None`` (BoTorch's default, probit), a prefopt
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
        return ProbitLikelihood(noise=1.0)
    if type(likelihood) is PairwiseLogitLikelihood:
        return LogisticLikelihood(noise=1.0)
    raise UnsupportedError(
        "likelihood must be a prefopt ComparisonLikelihood (ProbitLikelihood, "
        "LogisticLikelihood, ...) or BoTorch's PairwiseProbitLikelihood or "
        f"PairwiseLogitLikelihood, got {type(likelihood).__name__}"
    )
