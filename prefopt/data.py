r"""The one container for preference feedback.

:class:`PreferenceData` holds every action shown or suggested (``datapoints``,
``n x d``), the comparisons between them (``comparisons``, ``m x 2`` long, row
``[w, l]`` meaning item ``w`` was preferred to item ``l``: BoTorch's
convention), a weight per comparison (0 marks padding in batched runs) and a
kind per comparison (:class:`ComparisonKind`: an answered preference or a
coactive suggestion, so that the two can carry different noise).

Appending re-indexes in exactly one place (:meth:`PreferenceData.append`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import IntEnum

import torch
from torch import Tensor

from prefopt.exceptions import InputDataError
from prefopt.validation import (  # re-exported: the generic checks live there
    as_index_tensor,
    as_tensor,
    check_count,
    check_step,
    validate_points,
)

__all__ = [
    "ComparisonKind",
    "PreferenceData",
    "check_count",
    "check_step",
    "equal_points",
    "validate_comparisons",
    "validate_points",
]


class ComparisonKind(IntEnum):
    """What a comparison record came from."""

    PREFERENCE = 0
    """The person was asked which of two actions they preferred."""
    COACTIVE = 1
    """The person suggested an action, recorded as ``suggested ≻ executed``."""


NUM_KINDS = len(ComparisonKind)


def equal_points(A: Tensor, B: Tensor) -> Tensor:
    r"""Which points of ``A`` equal which points of ``B`` exactly (the nugget's :math:`\delta`).

    Args:
        A: `batch x n1 x d`; B: `batch' x n2 x d` (batch dims broadcast).

    Returns:
        `batch x n1 x n2` bool.

    All coordinates are compared, but only for the pairs whose first coordinates
    agree: one `n1 x n2` pass instead of ``d`` passes and an `n1 x n2 x d`
    temporary, and nothing more where no first coordinates coincide (new test
    points).
    """
    first = A[..., :, None, 0] == B[..., None, :, 0]  # batch x n1 x n2
    if A.shape[-1] == 1 or not bool(first.any()):
        return first
    batch = first.shape[:-2]
    idx = first.nonzero(as_tuple=True)  # (batch indices..., i, j) of the candidates
    A_rows = A.expand(*batch, *A.shape[-2:])[idx[:-1]]  # candidates x d
    B_rows = B.expand(*batch, *B.shape[-2:])[(*idx[:-2], idx[-1])]
    return first.index_put_(idx, (A_rows == B_rows).all(-1))


def validate_comparisons(
    comparisons: Tensor,
    num_points: int,
    weights: Tensor | None = None,
    name: str = "comparisons",
) -> Tensor:
    """Check that ``comparisons`` is a ``batch_shape x m x 2`` long index tensor.

    Rows with a positive weight must index two different points in
    ``[0, num_points)``; rows of weight 0 (padding) only need valid indices.

    Raises:
        InputDataError: On the wrong dtype or shape, indices out of range, or an
            item compared with itself.
    """
    if not isinstance(comparisons, Tensor):  # (array-likes of integers are converted)
        comparisons = as_index_tensor(comparisons, name)
    if comparisons.dtype not in (torch.int64, torch.int32):
        raise InputDataError(
            f"{name} must be `batch_shape x m x 2` long (int64) indices, got "
            f"{comparisons.dtype} of shape {tuple(comparisons.shape)}"
        )
    if comparisons.dim() < 2 or comparisons.shape[-1] != 2:
        raise InputDataError(
            f"{name} must be `batch_shape x m x 2`, got shape {tuple(comparisons.shape)}"
        )
    if comparisons.numel() > 0:
        lo, hi = int(comparisons.min()), int(comparisons.max())
        if lo < 0 or hi >= num_points:
            raise InputDataError(
                f"{name} must index points in [0, {num_points}), got indices in [{lo}, {hi}]"
            )
        same = comparisons[..., 0] == comparisons[..., 1]
        if weights is not None:
            same = same & (weights > 0)
        if same.any():
            raise InputDataError(
                f"{name} compares an item with itself ({int(same.sum())} row(s)); "
                "drop such rows or give them weight 0"
            )
    return comparisons.long()


@dataclass
class PreferenceData:
    r"""Datapoints, comparisons, their weights and kinds.

    Attributes:
        datapoints: `n x d` float64 actions (shown or suggested).
        comparisons: `m x 2` long, row ``[w, l]`` means ``w ≻ l``.
        weights: `m` float64, the weight of each comparison's log-likelihood
            (0 marks padding).
        kinds: `m` long, a :class:`ComparisonKind` per comparison.
    """

    datapoints: Tensor
    comparisons: Tensor = field(default_factory=lambda: torch.zeros(0, 2, dtype=torch.long))
    weights: Tensor | None = None
    kinds: Tensor | None = None

    def __post_init__(self) -> None:
        X = validate_points(self.datapoints)
        if X.dim() != 2:
            raise InputDataError(
                f"PreferenceData holds one run: datapoints must be `n x d`, got {tuple(X.shape)}"
            )
        if not isinstance(self.comparisons, Tensor) or self.comparisons.dim() != 2:
            got = getattr(self.comparisons, "shape", type(self.comparisons).__name__)
            raise InputDataError(f"comparisons must be an `m x 2` tensor, got {got}")
        m = self.comparisons.shape[0]
        if self.weights is None:
            self.weights = torch.ones(m, dtype=X.dtype, device=X.device)
        if self.kinds is None:
            self.kinds = torch.zeros(m, dtype=torch.long, device=X.device)
        self.weights = per_comparison(self.weights, (m,), "weights").to(X).contiguous()
        self.kinds = per_comparison(self.kinds, (m,), "kinds").long().contiguous()
        self.comparisons = validate_comparisons(self.comparisons, X.shape[0], self.weights)
        check_weights_and_kinds(self.weights, self.kinds, self.comparisons.shape[:-1])

    @property
    def num_points(self) -> int:
        """Number of datapoints ``n``."""
        return self.datapoints.shape[0]

    @property
    def num_comparisons(self) -> int:
        """Number of comparison rows ``m`` (padding included)."""
        return self.comparisons.shape[0]

    def append(
        self,
        new_points: Tensor,
        new_comparisons: Tensor,
        *,
        weights: Tensor | None = None,
        kinds: Tensor | ComparisonKind | None = None,
    ) -> PreferenceData:
        r"""Return new data with ``new_points`` appended and comparisons re-indexed.

        Args:
            new_points: `k x d` points; they get indices ``n .. n + k - 1``.
            new_comparisons: `p x 2` long indices into ``cat(datapoints, new_points)``
                (so existing points keep their indices).
            weights: `p` weights (default 1).
            kinds: `p` kinds or one :class:`ComparisonKind` for all (default
                preference).

        Returns:
            A new :class:`PreferenceData`; ``self`` is unchanged.
        """
        new_points = validate_points(new_points, "new_points", min_points=0)
        new_comparisons = as_index_tensor(new_comparisons, "new_comparisons")
        weights = None if weights is None else as_tensor(weights, "weights")
        if new_points.shape[-1] != self.datapoints.shape[-1]:
            raise InputDataError(
                f"new_points must be `k x {self.datapoints.shape[-1]}`, got "
                f"{tuple(new_points.shape)}"
            )
        if not isinstance(new_comparisons, Tensor) or new_comparisons.dim() != 2:
            got = getattr(new_comparisons, "shape", type(new_comparisons).__name__)
            raise InputDataError(f"new_comparisons must be a `p x 2` tensor, got {got}")
        p = new_comparisons.shape[0]
        if isinstance(kinds, ComparisonKind | int):
            kinds = torch.full((p,), int(kinds), dtype=torch.long)
        X = torch.cat([self.datapoints, new_points.to(self.datapoints)], dim=0)
        assert self.weights is not None and self.kinds is not None
        return PreferenceData(
            datapoints=X,
            comparisons=torch.cat(
                [self.comparisons, validate_comparisons(new_comparisons, len(X), None)], dim=0
            ),
            weights=torch.cat(
                [self.weights, torch.ones(p).to(self.weights) if weights is None else weights]
            ),
            kinds=torch.cat(
                [self.kinds, torch.zeros(p, dtype=torch.long) if kinds is None else kinds]
            ),
        )

    def index_of(self, x: Tensor, atol: float = 0.0) -> int | None:
        """Index of the first datapoint equal to ``x`` (within ``atol``), or None."""
        hit = ((self.datapoints - x).abs() <= atol).all(dim=-1).nonzero()
        return int(hit[0]) if hit.numel() else None


def check_new_observations(X: Tensor, Y: Tensor, dim: int) -> None:
    """Validate ``condition_on_observations`` input: `... x q x d` points, `... x m x 2` indices.

    Raises:
        InputDataError: On points of another dimension or not finite, or indices of
            ``Y`` outside ``[0, q)`` (they index the new points only).
    """
    validate_points(X, "X", min_points=0)
    if X.shape[-1] != dim:
        raise InputDataError(f"X must be `... x q x {dim}`, got shape {tuple(X.shape)}")
    q = X.shape[-2]
    if Y.numel() and (int(Y.min()) < 0 or int(Y.max()) >= q):
        raise InputDataError(
            f"Y must index the {q} new points of X, in [0, {q}); got indices in "
            f"[{int(Y.min())}, {int(Y.max())}]"
        )


def per_comparison(t: Tensor, shape: torch.Size | tuple[int, ...], name: str) -> Tensor:
    """``t`` (weights or kinds) expanded to `batch_shape x m`, or a clear error.

    Kinds must be integers (a float kind would be truncated), weights numbers
    (not bool); either may broadcast (e.g. one value for all comparisons).
    """
    t = as_tensor(t, name, dtype=torch.long if name == "kinds" else torch.float64)
    if not isinstance(t, Tensor) or t.dtype == torch.bool:
        got = t.dtype if isinstance(t, Tensor) else type(t).__name__
        raise InputDataError(f"{name} must be a numeric tensor of shape {tuple(shape)}, got {got}")
    if name == "kinds" and t.is_floating_point():
        raise InputDataError(f"kinds must be integer ComparisonKind values (long), got {t.dtype}")
    try:
        return t.expand(*shape)
    except RuntimeError:
        raise InputDataError(
            f"{name} must have shape {tuple(shape)} (one per comparison), got {tuple(t.shape)}"
        ) from None


def check_weights_and_kinds(weights: Tensor, kinds: Tensor, shape: torch.Size) -> None:
    """Validate per-comparison weights (finite, >= 0) and kinds (known values)."""
    if weights.shape != shape:
        raise InputDataError(
            f"weights must have shape {tuple(shape)} (one per comparison), got "
            f"{tuple(weights.shape)}"
        )
    if not torch.isfinite(weights).all() or (weights < 0).any():
        raise InputDataError("weights must be finite and non-negative")
    if kinds.shape != shape:
        raise InputDataError(
            f"kinds must have shape {tuple(shape)} (one per comparison), got {tuple(kinds.shape)}"
        )
    if kinds.numel() and (int(kinds.min()) < 0 or int(kinds.max()) >= NUM_KINDS):
        raise InputDataError(
            f"kinds must be ComparisonKind values in [0, {NUM_KINDS}), got "
            f"[{int(kinds.min())}, {int(kinds.max())}]"
        )
