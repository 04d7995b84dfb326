r"""CoSpar and DPS in BoTorch's generation style, for any BoTorch model.

BoTorch's ``SamplingStrategy`` (e.g. ``MaxPosteriorSampling``) maps candidate
points `batch_shape x N x d` to chosen points `batch_shape x num_samples x d`.
:class:`CoSparSampling` and :class:`DPSSampling` follow it: they
draw joint posterior samples of the model on ``X`` (pathwise and cached for a
:class:`~prefopt.models.PreferenceGP`, ``rsample_from_base_samples`` for any
other BoTorch model) and return the argmax of each, with draws from the
``torch.Generator`` given at construction so the caller's global RNG is left
alone. Unlike ``MaxPosteriorSampling`` they need no ``objective``: the model
has one output, the utility.

Example:
    >>> from botorch.models import PairwiseGP
    >>> model = PairwiseGP(X, comparisons)
    >>> pair = DPSSampling(model, generator=g)(candidates)  # 2 x d
"""

from __future__ import annotations

import torch
from botorch.generation.sampling import SamplingStrategy
from botorch.models.model import Model
from torch import Tensor

from prefopt.acquisition.base import check_candidates
from prefopt.acquisition.posterior_sampling import select_argmax
from prefopt.exceptions import UnsupportedError
from prefopt.models.sampling import joint_samples
from prefopt.random import GeneratorLike

__all__ = ["CoSparSampling", "DPSSampling"]


class CoSparSampling(SamplingStrategy):
    r"""CoSpar's selection: the argmaxes of ``num_samples`` joint posterior draws on ``X``.

    The ``num_samples`` actions CoSpar executes in one iteration (duplicates
    are kept, as CoSpar does). Ask the person about every pair of them and
    about each against recently executed actions
    (:func:`~prefopt.acquisition.cospar_pairs`).
    """

    def __init__(self, model: Model, *, generator: GeneratorLike = None) -> None:
        """Create the strategy.

        Args:
            model: A BoTorch model with one output.
            generator: Source of the posterior draws (default: torch's global RNG).

        Raises:
            UnsupportedError: If the model has more than one output (the argmax
                of a draw needs one utility; a multi-output model needs an
                objective, e.g. BoTorch's ``MaxPosteriorSampling``).
        """
        num_outputs = getattr(model, "num_outputs", 1)
        if num_outputs != 1:
            raise UnsupportedError(
                f"{type(self).__name__} needs a model with one output (the utility), got "
                f"num_outputs = {num_outputs}; use BoTorch's MaxPosteriorSampling with an "
                "objective for a multi-output model"
            )
        super().__init__()
        self.model = model
        self.generator = generator

    def forward(self, X: Tensor, num_samples: int = 1) -> Tensor:
        """Choose ``num_samples`` points of ``X``.

        Args:
            X: `batch_shape x N x d` (or `N x d`) candidates; ``batch_shape``
                broadcasts with the model's.
            num_samples: Number of joint draws (one chosen point each).

        Returns:
            `batch_shape x num_samples x d` chosen points.
        """
        X = check_candidates(X, self.model)
        with torch.no_grad():
            samples = joint_samples(self.model, X, num_samples, generator=self.generator)
        return select_argmax(samples, X).points  # batch x num_samples x d


class DPSSampling(CoSparSampling):
    r"""Dueling Posterior Sampling: the argmaxes of two independent posterior draws.

    The pair to duel: `batch_shape x 2 x d`. ``num_samples`` counts duels: with
    ``k`` duels the result is `batch_shape x 2k x d`, consecutive rows paired.
    """

    def forward(self, X: Tensor, num_samples: int = 1) -> Tensor:
        """Choose ``num_samples`` duels (two points each) of ``X`` (`batch_shape x N x d`)."""
        return super().forward(X, 2 * num_samples)
