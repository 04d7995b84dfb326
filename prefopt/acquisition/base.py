r"""What a query strategy returns, and the base class of the strategies.

A :class:`Query` says which actions to execute (``points``) and which pairs of
actions to ask the person about (``pairs``, indices into ``items``: the new
actions followed by the buffer of recently executed actions). A
:class:`QueryStrategy` follows BoTorch's ``generation`` style: the model is bound
at construction, candidates go in, a :class:`Query` comes out, and every random
draw takes a ``torch.Generator``. The preference loop runs strategies through
the protocol of :mod:`prefopt.acquisition.protocol`, which builds these each
iteration from the current model.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

from botorch.models.model import Model
from torch import Tensor

from prefopt.data import validate_points
from prefopt.exceptions import InputDataError
from prefopt.random import GeneratorLike

__all__ = ["Query", "QueryStrategy", "check_candidates"]


@dataclass(frozen=True)
class Query:
    r"""Actions to execute and pairs to ask about, batched over runs.

    Attributes:
        points: `batch x k x d` actions to execute, in order.
        candidate_indices: `batch x k` rows of the candidate set the actions came
            from (None when they were optimized in a continuous box).
        items: `batch x (k + b) x d` the actions that ``pairs`` refer to: the ``k``
            new actions, then the ``b`` buffered (recently executed) actions.
        pairs: `batch x p x 2` long indices into ``items``.
        pair_mask: `batch x p` bool, False for pairs not to ask (identical
            actions, empty buffer slots).
    """

    points: Tensor
    candidate_indices: Tensor | None
    items: Tensor
    pairs: Tensor
    pair_mask: Tensor

    @property
    def num_new(self) -> int:
        """Number ``k`` of new actions per run."""
        return self.points.shape[-2]


class QueryStrategy(ABC):
    """Base class: a strategy bound to a model that maps candidates to a :class:`Query`."""

    def __init__(self, model: Model) -> None:
        """Bind the strategy to ``model`` (a BoTorch model with one output)."""
        self.model = model

    @abstractmethod
    def __call__(
        self,
        candidates: Tensor,
        *,
        buffer: Tensor | None = None,
        buffer_mask: Tensor | None = None,
        generator: GeneratorLike = None,
    ) -> Query:
        """Choose what to ask next.

        Args:
            candidates: `N x d` (shared) or `batch x N x d` candidate actions.
            buffer: `batch x b' x d` recently executed actions, most recent last.
            buffer_mask: `batch x b'` bool, False for empty buffer slots.
            generator: Source of randomness.
        """


def check_candidates(candidates: Tensor, model: Model) -> Tensor:
    """Validate a candidate set against the model's input dimension.

    Raises:
        InputDataError: On an empty set, non-finite values or a wrong dimension.
    """
    if isinstance(candidates, Tensor) and candidates.dim() >= 2 and candidates.shape[-2] == 0:
        raise InputDataError(
            f"the candidate set is empty: expected `N x d` with N >= 1, got "
            f"{tuple(candidates.shape)}"
        )
    candidates = validate_points(candidates, "candidates")
    X = getattr(model, "datapoints", None)
    if isinstance(X, Tensor) and X.shape[-1] != candidates.shape[-1]:
        raise InputDataError(
            f"candidates must have dimension d = {X.shape[-1]} like the model's "
            f"datapoints, got shape {tuple(candidates.shape)}"
        )
    return candidates
