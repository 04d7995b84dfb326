r"""The one container for preference feedback.

:class:`PreferenceData` holds every action shown or suggested (``datapoints``,
``n x d``), the comparisons between them (``comparisons``, ``m x 2`` long, row
``[w, l]`` meaning item ``w`` was preferred to item ``l``: BoTorch's
convention), a weight per comparison (0 marks padding in batched runs) and a
kind per comparison (:class:`ComparisonKind`: an answered preference or a
coactive suggestion, so that the two can carry different noise), and an answer
per row (:class:`AnswerType`: a strict preference, a tie, a graded preference
or an ordinal label of one action, with its ``level`` on the labelling scale).

A row ``[i, j]`` of a tie is symmetric in ``i, j`` and stored once; an ordinal
label of item ``i`` is the row ``[i, i]`` (it observes one latent value).

Appending re-indexes in exactly one place (:meth:`PreferenceData.append`);
:meth:`PreferenceData.append_tie` and :meth:`PreferenceData.append_label` add
one answer of those types in one call.
"""

from __future__ import annotations

import math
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
    "AnswerType",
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


class AnswerType(IntEnum):
    """What a person answered on a row (the outcome its likelihood observes)."""

    STRICT = 0
    """``w`` is preferred to ``l`` (no grade)."""
    TIE = 1
    """No preference between the two items (symmetric)."""
    SLIGHT = 2
    """``w`` is a little better than ``l`` (graded)."""
    CLEAR = 3
    """``w`` is a lot better than ``l`` (graded)."""
    LABEL = 4
    """An ordinal label (``level``) of the single item of the row ``[i, i]``."""


NUM_ANSWERS = len(AnswerType)


def check_answers(
    comparisons: Tensor, answers: Tensor, levels: Tensor, weights: Tensor | None = None
) -> None:
    """Validate the answer type and label level of each row.

    Args:
        comparisons: `batch_shape x m x 2` long rows.
        answers: `batch_shape x m` long :class:`AnswerType` values.
        levels: `batch_shape x m` long label levels (``>= 0`` on label rows).
        weights: `batch_shape x m` weights; rows of weight 0 (padding) are not checked
            for their items.

    Raises:
        InputDataError: On unknown answer types, a label row whose two items differ,
            a negative level on a label row, or a row other than a label that
            compares an item with itself.
    """
    shape = comparisons.shape[:-1]
    for name, t in (("answers", answers), ("levels", levels)):
        if not isinstance(t, Tensor) or t.is_floating_point() or t.dtype == torch.bool:
            raise InputDataError(f"{name} must be a long tensor of shape {tuple(shape)}")
        if t.shape != shape:
            raise InputDataError(
                f"{name} must have shape {tuple(shape)} (one per row), got {tuple(t.shape)}"
            )
    if answers.numel() == 0:
        return
    if int(answers.min()) < 0 or int(answers.max()) >= NUM_ANSWERS:
        raise InputDataError(
            f"answers must be AnswerType values in [0, {NUM_ANSWERS}), got "
            f"[{int(answers.min())}, {int(answers.max())}]"
        )
    live = torch.ones_like(answers, dtype=torch.bool) if weights is None else weights > 0
    label = answers == AnswerType.LABEL
    same = comparisons[..., 0] == comparisons[..., 1]
    if bool((label & ~same & live).any()):
        raise InputDataError("a label row must be [i, i] (it observes one item)")
    if bool((label & (levels < 0)).any()):
        raise InputDataError(f"label rows need a level >= 0, got {levels[label].min().item()}")
    if bool((~label & same & live).any()):
        kind = "a tie" if bool((same & live & (answers == AnswerType.TIE)).any()) else "a row"
        raise InputDataError(
            f"{kind} compares an item with itself ({int((~label & same & live).sum())} "
            "row(s)); only label rows are [i, i]"
        )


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
        lo, hi = (int(v) for v in torch.aminmax(comparisons))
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
        answers: `m` long, an :class:`AnswerType` per row (default all strict).
        levels: `m` long, the label level of each label row (ignored elsewhere;
            default 0).
    """

    datapoints: Tensor
    comparisons: Tensor = field(default_factory=lambda: torch.zeros(0, 2, dtype=torch.long))
    weights: Tensor | None = None
    kinds: Tensor | None = None
    answers: Tensor | None = None
    levels: Tensor | None = None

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
        if self.answers is None:
            self.answers = torch.zeros(m, dtype=torch.long, device=X.device)
        if self.levels is None:
            self.levels = torch.zeros(m, dtype=torch.long, device=X.device)
        self.weights = per_comparison(self.weights, (m,), "weights").to(X).contiguous()
        self.kinds = per_comparison(self.kinds, (m,), "kinds").long().contiguous()
        self.answers = per_comparison(self.answers, (m,), "answers").contiguous()
        self.levels = per_comparison(self.levels, (m,), "levels").contiguous()
        check_answers(self.comparisons, self.answers, self.levels, self.weights)
        pairs = self.weights * (self.answers != AnswerType.LABEL)  # label rows are [i, i]
        self.comparisons = validate_comparisons(self.comparisons, X.shape[0], pairs)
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
        answers: Tensor | AnswerType | None = None,
        levels: Tensor | None = None,
    ) -> PreferenceData:
        r"""Return new data with ``new_points`` appended and comparisons re-indexed.

        Args:
            new_points: `k x d` points; they get indices ``n .. n + k - 1``.
            new_comparisons: `p x 2` long indices into ``cat(datapoints, new_points)``
                (so existing points keep their indices).
            weights: `p` weights (default 1).
            kinds: `p` kinds or one :class:`ComparisonKind` for all (default
                preference).
            answers: `p` answer types or one :class:`AnswerType` for all (default
                strict).
            levels: `p` label levels (default 0; read on label rows only).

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
        if isinstance(answers, AnswerType | int):
            answers = torch.full((p,), int(answers), dtype=torch.long)
        X = torch.cat([self.datapoints, new_points.to(self.datapoints)], dim=0)
        assert self.weights is not None and self.kinds is not None
        assert self.answers is not None and self.levels is not None
        zeros = torch.zeros(p, dtype=torch.long)
        answers = zeros if answers is None else answers
        levels = zeros if levels is None else levels
        check_answers(new_comparisons, answers, levels, weights)
        pairs = None if weights is None else weights * (answers != AnswerType.LABEL)
        if pairs is None:
            pairs = (answers != AnswerType.LABEL).to(torch.float64)
        return PreferenceData(
            datapoints=X,
            comparisons=torch.cat(
                [self.comparisons, validate_comparisons(new_comparisons, len(X), pairs)], dim=0
            ),
            weights=torch.cat(
                [self.weights, torch.ones(p).to(self.weights) if weights is None else weights]
            ),
            kinds=torch.cat(
                [self.kinds, torch.zeros(p, dtype=torch.long) if kinds is None else kinds]
            ),
            answers=torch.cat([self.answers, answers.long()]),
            levels=torch.cat([self.levels, levels.long()]),
        )

    def _item(self, item: int | Tensor) -> tuple[Tensor, int]:
        """``(points to append, index)`` of an item given by index or as a `d` point."""
        d = self.datapoints.shape[-1]
        if isinstance(item, Tensor) and item.is_floating_point():
            if item.shape != (d,):
                raise InputDataError(f"a point must have shape ({d},), got {tuple(item.shape)}")
            found = self.index_of(item.to(self.datapoints))
            if found is not None:
                return self.datapoints.new_zeros(0, d), found
            return item.reshape(1, d), self.num_points
        index = int(item)
        if not 0 <= index < self.num_points:
            raise InputDataError(f"item index must be in [0, {self.num_points}), got {index}")
        return self.datapoints.new_zeros(0, d), index

    def append_answer(
        self,
        first: int | Tensor,
        second: int | Tensor,
        answer: AnswerType = AnswerType.STRICT,
        *,
        weight: float = 1.0,
        kind: ComparisonKind = ComparisonKind.PREFERENCE,
    ) -> PreferenceData:
        r"""One answer about two items: ``first`` vs ``second`` (strict, tie or graded).

        Args:
            first: The preferred item (any item for a tie): an index, or a `d` point
                (appended unless an equal datapoint exists).
            second: The other item, likewise.
            answer: :attr:`AnswerType.STRICT`, ``TIE``, ``SLIGHT`` or ``CLEAR``.
            weight: The row's weight.
            kind: The row's :class:`ComparisonKind`.

        Raises:
            InputDataError: For a label answer (use :meth:`append_label`) or an item
                compared with itself.
        """
        if AnswerType(answer) == AnswerType.LABEL:
            raise InputDataError("a label observes one item: use append_label")
        new_a, i = self._item(first)
        data = self.append(new_a, torch.zeros(0, 2, dtype=torch.long))
        new_b, j = data._item(second)
        return data.append(
            new_b,
            torch.tensor([[i, j]]),
            weights=torch.tensor([float(weight)]),
            kinds=torch.tensor([int(kind)]),
            answers=torch.tensor([int(answer)]),
        )

    def append_tie(
        self, first: int | Tensor, second: int | Tensor, **kwargs: object
    ) -> PreferenceData:
        """One tie (no preference) between two items; see :meth:`append_answer`."""
        return self.append_answer(first, second, AnswerType.TIE, **kwargs)  # type: ignore[arg-type]

    def append_label(
        self, item: int | Tensor, level: int, *, weight: float = 1.0
    ) -> PreferenceData:
        r"""One ordinal label ``level`` (``0 .. K - 1`` on the labelling scale) of one item.

        Args:
            item: An index, or a `d` point (appended unless an equal datapoint exists).
            level: The label, an int ``>= 0`` (the likelihood checks it against its scale).
            weight: The row's weight.
        """
        if isinstance(level, bool) or not isinstance(level, int) or level < 0:
            raise InputDataError(f"a label level must be an int >= 0, got {level!r}")
        new, i = self._item(item)
        return self.append(
            new,
            torch.tensor([[i, i]]),
            weights=torch.tensor([float(weight)]),
            answers=torch.tensor([int(AnswerType.LABEL)]),
            levels=torch.tensor([level]),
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
    if weights.numel():  # one reduction: a NaN makes both ends NaN, failing ``>= 0``
        low, high = (float(v) for v in torch.aminmax(weights))
        if not (low >= 0 and high < math.inf):
            raise InputDataError(
                f"weights must be finite and non-negative, got values in [{low}, {high}]"
            )
    if kinds.shape != shape:
        raise InputDataError(
            f"kinds must have shape {tuple(shape)} (one per comparison), got {tuple(kinds.shape)}"
        )
    if kinds.numel():
        low_k, high_k = (int(v) for v in torch.aminmax(kinds))
        if low_k < 0 or high_k >= NUM_KINDS:
            raise InputDataError(
                f"kinds must be ComparisonKind values in [0, {NUM_KINDS}), got [{low_k}, {high_k}]"
            )
