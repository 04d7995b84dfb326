r"""PreferenceGP's data: validation, consolidation, storage and the data attributes.

A base of :class:`~prefopt.models.preference_gp.PreferenceGP`. :meth:`_set_data`
validates datapoints (`batch_shape x n x d`), comparisons (`batch_shape x m x 2`),
weights and kinds (`batch_shape x m`), merges near-duplicate datapoints as
``PairwiseGP`` does (:mod:`prefopt.models.consolidation`), stores the result and
forgets every cached Laplace result; the properties give the data the way
BoTorch's code reads it (``datapoints``, ``train_inputs``, ``batch_shape``, ...).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, cast

import torch
from torch import Tensor

from prefopt.data import (
    check_weights_and_kinds,
    per_comparison,
    validate_comparisons,
    validate_points,
)
from prefopt.exceptions import InputDataError
from prefopt.models.consolidation import consolidate
from prefopt.validation import as_index_tensor, broadcast_batch

__all__ = ["PreferenceGPData"]


def _expanded(t: Tensor, shape: tuple[int, ...]) -> Tensor:
    """``t`` itself where it has ``shape`` already (so ``model.datapoints is X``), else expanded."""
    return t if t.shape == shape else t.expand(shape)


class PreferenceGPData:
    """The data of a :class:`~prefopt.models.preference_gp.PreferenceGP` and its attributes.

    A base class (not a model on its own): the model sets the consolidation
    options before its first :meth:`_set_data`.
    """

    _datapoints: Tensor | None
    _comparisons: Tensor | None
    _weights: Tensor | None
    _kinds: Tensor | None
    unconsolidated_datapoints: Tensor | None
    unconsolidated_comparisons: Tensor | None
    consolidated_indices: Tensor | None
    _consolidate_rtol: float
    _consolidate_atol: float
    _consolidate: bool

    if TYPE_CHECKING:  # the model's
        input_transform: Any

        def _cleared_caches(self) -> dict[str, Any]: ...

    def _set_data(
        self,
        datapoints: Tensor | None,
        comparisons: Tensor | None,
        weights: Tensor | None,
        kinds: Tensor | None,
    ) -> None:
        """Validate, consolidate and store the data; forget every cached result."""
        reset = self._cleared_caches()
        if datapoints is None or comparisons is None:
            self.__dict__.update(
                reset,
                _datapoints=None,
                _comparisons=None,
                _weights=None,
                _kinds=None,
                unconsolidated_datapoints=None,
                unconsolidated_comparisons=None,
                consolidated_indices=None,
            )
            return
        datapoints = validate_points(datapoints)
        comparisons = as_index_tensor(comparisons, "comparisons")
        if comparisons.dim() < 2:
            raise InputDataError(
                f"comparisons must be `batch_shape x m x 2`, got {tuple(comparisons.shape)}"
            )
        batch_shape = broadcast_batch(
            datapoints=datapoints.shape[:-2], comparisons=comparisons.shape[:-2]
        )
        m = comparisons.shape[-2]
        if weights is None:
            weights = torch.ones(*batch_shape, m, dtype=datapoints.dtype, device=datapoints.device)
        if kinds is None:
            kinds = torch.zeros(*batch_shape, m, dtype=torch.long, device=datapoints.device)
        weights = per_comparison(weights, (*batch_shape, m), "weights")
        kinds = per_comparison(kinds, (*batch_shape, m), "kinds")
        comparisons = validate_comparisons(comparisons, datapoints.shape[-2], weights)
        raw_X, raw_comps = datapoints, comparisons
        indices = None
        merged = None
        if self._consolidate and not batch_shape:
            merged = consolidate(
                datapoints,
                comparisons,
                weights.to(datapoints),
                self._consolidate_rtol,
                self._consolidate_atol,
            )
        if merged is not None:
            datapoints, comparisons, indices = merged.datapoints, merged.comparisons, merged.indices
            weights = merged.weights
        weights = weights.to(datapoints).expand(*batch_shape, m)
        kinds = kinds.long().expand(*batch_shape, m)
        self.__dict__.update(
            reset,
            _datapoints=_expanded(datapoints, (*batch_shape, *datapoints.shape[-2:])),
            _comparisons=_expanded(comparisons, (*batch_shape, m, 2)),
            _weights=weights,
            _kinds=kinds,
            unconsolidated_datapoints=raw_X,
            unconsolidated_comparisons=raw_comps,
            consolidated_indices=indices,
        )
        check_weights_and_kinds(weights, kinds, comparisons.shape[:-1])

    def _learn_input_transform(self) -> None:
        """Fit the input transform's coefficients (e.g. ``Normalize`` bounds) to the data."""
        tf = self.input_transform
        if self._datapoints is None:
            return
        tf.to(self._datapoints)
        tf.train()
        tf(self._datapoints)  # learn coefficients (e.g. Normalize bounds)
        tf.eval()

    # ------------------------------------------------------------------ access
    def _has_no_data(self) -> bool:
        """True for a prior-only model (``PreferenceGP(None, None)``)."""
        return self._datapoints is None

    def _require_data(self, what: str) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        if (
            self._datapoints is None
            or self._comparisons is None
            or self._weights is None
            or self._kinds is None
        ):
            raise InputDataError(
                f"{what} needs data: this PreferenceGP was built without datapoints and "
                "comparisons (add them with set_train_data or condition_on_observations)"
            )
        return self._datapoints, self._comparisons, self._weights, self._kinds

    @property
    def datapoints(self) -> Tensor:
        """`batch_shape x n x d` datapoints (untransformed, consolidated); ``None`` without data."""
        return cast(Tensor, self._datapoints)  # None only for a prior-only model

    @property
    def comparisons(self) -> Tensor:
        """`batch_shape x m x 2` long comparisons into :attr:`datapoints`; ``None`` without data."""
        return cast(Tensor, self._comparisons)  # None only for a prior-only model

    @property
    def weights(self) -> Tensor:
        """`batch_shape x m` comparison weights; ``None`` without data."""
        return cast(Tensor, self._weights)  # None only for a prior-only model

    @property
    def kinds(self) -> Tensor:
        """`batch_shape x m` comparison kinds; ``None`` without data."""
        return cast(Tensor, self._kinds)  # None only for a prior-only model

    @property
    def train_inputs(self) -> tuple[Tensor, ...]:
        """``(datapoints,)`` as given (``()`` without data), as BoTorch's code expects."""
        X = self.unconsolidated_datapoints
        return () if X is None else (X,)

    @property
    def train_targets(self) -> Tensor | None:
        """The comparisons as given, as BoTorch's code expects."""
        return self.unconsolidated_comparisons

    @property
    def batch_shape(self) -> torch.Size:
        """The batch shape of the model (empty without data)."""
        return torch.Size() if self._datapoints is None else self._datapoints.shape[:-2]

    @property
    def num_outputs(self) -> int:
        """One latent utility."""
        return 1

    # Input transforms are applied inside the model; Model's train/eval swapping of
    # train_inputs is not used.
    def _set_transformed_inputs(self) -> None:
        pass

    def _revert_to_original_inputs(self) -> None:
        pass

    def _transform(self, X: Tensor) -> Tensor:
        tf = getattr(self, "input_transform", None)
        return X if tf is None else tf.preprocess_transform(X)
