r"""Simulated people who answer pairwise preference queries.

A :class:`SimulatedUser` holds a hidden utility :math:`u` and answers "which
of these two do you prefer?" for pairs of actions. With
:math:`\Delta = u(x_a) - u(x_b)` and noise :math:`c`, the first item wins with
probability

- ``"deterministic"``: 1 if :math:`\Delta > 0`, 0 if :math:`\Delta < 0`, and
  1/2 on exact ties (ties broken uniformly at random, as the reference CoSpar
  and LineCoSpar simulations do);
- ``"probit"``: :math:`\Phi(\Delta / (\sqrt 2 c))` (Chu & Ghahramani, CoSpar's
  convention; the default of :class:`~prefopt.models.likelihoods.ProbitLikelihood`);
- ``"logistic"``: :math:`\sigma(\Delta / c)` (LineCoSpar, DPS);
- ``"linear-clipped"``: :math:`\min(1, \max(0, 1/2 + \Delta / c))` (DPS's
  linear noise with slope :math:`1/c`).

On top of the link, B-Pref-style irrationality (Lee et al., 2021): a query is
*skipped* with probability ``skip_probability`` (or when both utilities are
below ``skip_below``); the person is *indifferent* (a tie record) when
:math:`|\Delta| \le` ``tie_tolerance``; otherwise the link's answer is flipped
with probability ``mistake_probability``. Ties and skips are kept as their
own records, never as 1/2 labels.

Every call draws one `batch_shape x p x 3` block of uniforms from the
generator, so a batched call equals a loop of per-run calls on the same
generator, run after run.

Ties, graded answers and ordinal labels come from a known generative model
(:meth:`SimulatedUser.answer_values`, :meth:`SimulatedUser.label_values`): the
person perceives :math:`y = \Delta + e` with the link's noise :math:`e`
(:math:`N(0, 2c^2)` for ``"probit"``, logistic of scale :math:`c` for
``"logistic"``, none for ``"deterministic"``) and answers "no preference" when
:math:`|y| \le` ``band``, "a lot better" when :math:`|y| >` ``grade_cut``, and
"a little better" in between; a label of action :math:`x` is the number of
``label_thresholds`` below :math:`u(x) + e_o`, :math:`e_o \sim N(0,`
``label_noise`` :math:`^2)`. These are the likelihoods of
:class:`~prefopt.models.ordinal.AnswerLikelihood`.

References: docs/algorithms.md §1.2, §2.2, §5.4; K. Lee, L. Smith, A. Dragan,
P. Abbeel, "B-Pref: Benchmarking preference-based reinforcement learning",
NeurIPS Datasets and Benchmarks 2021.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

import torch
from torch import Tensor

from prefopt.data import AnswerType, ComparisonKind
from prefopt.exceptions import InputDataError, InputDataWarning, UnsupportedError
from prefopt.random import GeneratorLike
from prefopt.random import rand as prand
from prefopt.validation import as_generator, check_number, check_numbers

if TYPE_CHECKING:
    from prefopt.simulation.coactive import CoactiveFeedback


class CoactiveRule(Protocol):
    """A coactive feedback rule: executed actions in, :class:`CoactiveFeedback` out."""

    def __call__(
        self, executed: Tensor, *, generator: GeneratorLike = None
    ) -> CoactiveFeedback: ...


__all__ = ["LINKS", "CoactiveRule", "ComparisonResult", "SimulatedUser"]

LINKS = ("deterministic", "probit", "logistic", "linear-clipped")
"""The link names :class:`SimulatedUser` accepts."""


@dataclass(frozen=True)
class ComparisonResult:
    r"""The answers to `batch_shape x p` pairwise queries.

    Attributes:
        comparisons: `batch_shape x p x 2` long. For an answered row,
            ``[winner, loser]`` (BoTorch's convention); for a tied or skipped
            row, the pair in the order it was asked.
        answered: `batch_shape x p` bool, a strict preference was given.
        tied: `batch_shape x p` bool, the person was indifferent.
        skipped: `batch_shape x p` bool, the query went unanswered.
        prob_first: `batch_shape x p` float64, the link's probability that the
            first item of the asked pair wins (before mistakes).
    """

    comparisons: Tensor
    answered: Tensor
    tied: Tensor
    skipped: Tensor
    prob_first: Tensor

    @property
    def weights(self) -> Tensor:
        """`batch_shape x p` float64: 1 for answered rows, 0 for ties and skips."""
        return self.answered.to(torch.float64)

    @property
    def kinds(self) -> Tensor:
        """`batch_shape x p` long, all :attr:`ComparisonKind.PREFERENCE`."""
        return torch.full_like(
            self.answered, int(ComparisonKind.PREFERENCE), dtype=torch.long
        )

    def preferences(self) -> Tensor:
        """The answered rows of one run, `p' x 2` ``[winner, loser]``."""
        self._require_unbatched()
        return self.comparisons[self.answered]

    def ties(self) -> Tensor:
        """The tied pairs of one run, `t x 2`."""
        self._require_unbatched()
        return self.comparisons[self.tied]

    def _require_unbatched(self) -> None:
        if self.answered.dim() != 1:
            raise InputDataError(
                f"this accessor needs one run (`p x 2`), got batch shape "
                f"{tuple(self.answered.shape[:-1])}; use comparisons and weights"
            )


class SimulatedUser:
    r"""A simulated person with a hidden utility and a noisy, irrational answer model.

    Args:
        utility: The hidden utility, `batch_shape x d` -> `batch_shape`
            (e.g. an :class:`~prefopt.simulation.objectives.Objective`).
        link: One of :data:`LINKS`.
        noise: The link's noise :math:`c > 0` (unused by ``"deterministic"``).
        tie_tolerance: Indifference threshold: pairs with :math:`|\Delta| \le`
            this are recorded as ties (None: never indifferent; ``0.0``: exact
            equality is a tie instead of a coin flip).
        mistake_probability: Probability of flipping a strict answer.
        skip_probability: Probability of skipping a query at random.
        skip_below: Skip every query whose two utilities are both below this.
        coactive: Optional coactive rule (e.g. a
            :class:`~prefopt.simulation.coactive.CoSparGradientFeedback`) used by
            :meth:`suggest`.
        band: Indifference band of :meth:`answer_values` (on the perceived
            difference; 0: never indifferent).
        grade_cut: Perceived difference above which :meth:`answer_values` says
            "a lot better" (None: no grades).
        label_thresholds: Increasing thresholds of :meth:`label_values` (the
            labelling scale has one more level).
        label_noise: Noise sd of the perceived utility behind a label (>= 0).

    Raises:
        InputDataError: On an unknown link, a non-positive noise,
            probabilities outside [0, 1], a negative band or label noise, a grade
            cut not above the band, or thresholds not strictly increasing.
    """

    def __init__(
        self,
        utility: Callable[[Tensor], Tensor],
        link: str = "probit",
        noise: float = 0.05,
        *,
        tie_tolerance: float | None = None,
        mistake_probability: float = 0.0,
        skip_probability: float = 0.0,
        skip_below: float | None = None,
        coactive: CoactiveRule | None = None,
        band: float = 0.0,
        grade_cut: float | None = None,
        label_thresholds: Sequence[float] | None = None,
        label_noise: float = 0.0,
    ) -> None:
        check_number(noise, "noise", low=0.0, low_inclusive=False)
        check_numbers(
            mistake_probability=(mistake_probability, 0.0, 1.0),
            skip_probability=(skip_probability, 0.0, 1.0),
            tie_tolerance=(tie_tolerance, 0.0, None),
            skip_below=(skip_below, None, None),
        )
        if not callable(utility):
            raise InputDataError(
                f"utility must be callable, got {type(utility).__name__}"
            )
        if link not in LINKS:
            raise InputDataError(f"link must be one of {LINKS}, got {link!r}")
        if not (math.isfinite(noise) and noise > 0):
            raise InputDataError(
                f"noise must be a positive finite float, got {noise!r}"
            )
        for name, p in (
            ("mistake_probability", mistake_probability),
            ("skip_probability", skip_probability),
        ):
            if not 0.0 <= p <= 1.0:
                raise InputDataError(f"{name} must lie in [0, 1], got {p!r}")
        if tie_tolerance is not None and not tie_tolerance >= 0:
            raise InputDataError(
                f"tie_tolerance must be >= 0 or None, got {tie_tolerance!r}"
            )
        if not (math.isfinite(band) and band >= 0):
            raise InputDataError(f"band must be a finite float >= 0, got {band!r}")
        if grade_cut is not None and not (math.isfinite(grade_cut) and grade_cut > band):
            raise InputDataError(f"grade_cut must exceed the band {band}, got {grade_cut!r}")
        if not (math.isfinite(label_noise) and label_noise >= 0):
            raise InputDataError(f"label_noise must be a finite float >= 0, got {label_noise!r}")
        thresholds = None
        if label_thresholds is not None:
            thresholds = torch.as_tensor(label_thresholds, dtype=torch.float64).reshape(-1)
            if (
                thresholds.numel() < 1
                or not bool(torch.isfinite(thresholds).all())
                or bool((thresholds[1:] <= thresholds[:-1]).any())
            ):
                raise InputDataError(
                    f"label_thresholds must be finite and strictly increasing, got "
                    f"{thresholds.tolist()}"
                )
        self.band = float(band)
        self.grade_cut = grade_cut
        self.label_thresholds = thresholds
        self.label_noise = float(label_noise)
        self.utility = utility
        self.link = link
        self.noise = float(noise)
        self.tie_tolerance = tie_tolerance
        self.mistake_probability = float(mistake_probability)
        self.skip_probability = float(skip_probability)
        self.skip_below = skip_below
        self.coactive = coactive

    def suggest(
        self, executed: Tensor, *, generator: GeneratorLike = None
    ) -> CoactiveFeedback:
        """Coactive suggestions for executed actions, by the user's ``coactive`` rule.

        Args:
            executed: What the rule takes: `batch_shape x k x d` points or
                `batch_shape x k` grid indices.
            generator: The random generator.

        Raises:
            UnsupportedError: If the user has no coactive rule.
        """
        if self.coactive is None:
            raise UnsupportedError("this SimulatedUser has no coactive rule")
        return self.coactive(executed, generator=generator)

    def __repr__(self) -> str:
        return (
            f"SimulatedUser(link={self.link!r}, noise={self.noise}, "
            f"tie_tolerance={self.tie_tolerance}, mistake_probability="
            f"{self.mistake_probability}, skip_probability={self.skip_probability})"
        )

    def probability_first_wins(self, delta: Tensor) -> Tensor:
        r"""The link's probability that the first item wins, given :math:`\Delta`.

        Args:
            delta: Utility differences :math:`u(x_a) - u(x_b)`, any shape.

        Returns:
            Probabilities of the same shape.
        """
        z = delta / self.noise
        if self.link == "deterministic":
            return (torch.sign(delta) + 1) / 2
        if self.link == "probit":
            return torch.special.ndtr(z / math.sqrt(2.0))
        if self.link == "logistic":
            return torch.sigmoid(z)
        return (0.5 + z).clamp(0.0, 1.0)

    def compare(
        self, X: Tensor, pairs: Tensor, *, generator: GeneratorLike = None
    ) -> ComparisonResult:
        r"""Answer pairwise queries about points.

        Args:
            X: `batch_shape x k x d` float64 points.
            pairs: `batch_shape x p x 2` long indices into the ``k`` points
                (`p x 2` is broadcast over the batch).
            generator: The random generator.

        Returns:
            The :class:`ComparisonResult`, `batch_shape x p` rows.

        Raises:
            InputDataError: On bad shapes, NaN or out-of-range indices.
        """
        if not isinstance(X, Tensor) or not X.is_floating_point() or X.dim() < 2:
            raise InputDataError(
                f"X must be a floating `batch_shape x k x d` tensor, got "
                f"{getattr(X, 'shape', type(X).__name__)}"
            )
        if not torch.isfinite(X).all():
            raise InputDataError("X contains NaN or inf values")
        values = self.utility(X)
        if not isinstance(values, Tensor) or values.shape != X.shape[:-1]:
            raise InputDataError(
                f"utility must map `batch_shape x k x d` {tuple(X.shape)} to "
                f"`batch_shape x k` {tuple(X.shape[:-1])}, got "
                f"{getattr(values, 'shape', None)}"
            )
        return self.compare_values(values, pairs, generator=generator)

    def compare_values(
        self, values: Tensor, pairs: Tensor, *, generator: GeneratorLike = None
    ) -> ComparisonResult:
        r"""Answer pairwise queries given the hidden utilities of the items.

        Args:
            values: `batch_shape x k` utilities of the items.
            pairs: `batch_shape x p x 2` long indices into the ``k`` items
                (`p x 2` is broadcast over the batch).
            generator: The random generator.

        Returns:
            The :class:`ComparisonResult`, `batch_shape x p` rows.
        """
        generator = as_generator(generator)
        values = self._check_values(values)
        pairs = self._check_pairs(pairs, values)
        batch = values.shape[:-1]
        pairs = pairs.expand(*batch, *pairs.shape[-2:])  # batch_shape x p x 2
        ua = values.gather(-1, pairs[..., 0])  # batch_shape x p
        ub = values.gather(-1, pairs[..., 1])  # batch_shape x p
        delta = ua - ub
        u = prand((*pairs.shape[:-1], 3), generator, dtype=values.dtype)
        skipped = u[..., 0] < self.skip_probability
        if self.skip_below is not None:
            skipped = skipped | ((ua < self.skip_below) & (ub < self.skip_below))
        if self.tie_tolerance is not None:
            tied = (delta.abs() <= self.tie_tolerance) & ~skipped
        else:
            tied = torch.zeros_like(skipped)
        prob = self.probability_first_wins(delta)
        first = (u[..., 1] < prob) ^ (u[..., 2] < self.mistake_probability)
        oriented = torch.where(first.unsqueeze(-1), pairs, pairs.flip(-1))
        answered = ~(skipped | tied)
        comparisons = torch.where(answered.unsqueeze(-1), oriented, pairs)
        return ComparisonResult(comparisons, answered, tied, skipped, prob)

    def perceived_difference(self, delta: Tensor, uniforms: Tensor) -> Tensor:
        r""":math:`y = \Delta + e`, the link's noise drawn by inversion of ``uniforms``.

        Args:
            delta: Utility differences, any shape.
            uniforms: Uniforms in (0, 1) of the same shape.
        """
        u = uniforms.clamp(1e-300, 1.0 - 1e-16)
        if self.link == "probit":
            return delta + math.sqrt(2.0) * self.noise * torch.special.ndtri(u)
        if self.link == "logistic":
            return delta + self.noise * torch.logit(u)
        if self.link == "linear-clipped":
            return delta + self.noise * (u - 0.5)  # P(y > 0) = 1/2 + delta / c, clipped
        return delta

    def answer_values(
        self, values: Tensor, pairs: Tensor, *, generator: GeneratorLike = None
    ) -> tuple[Tensor, Tensor]:
        r"""Strict, tie and graded answers to pairwise queries (the generative model above).

        Args:
            values: `batch_shape x k` utilities of the items.
            pairs: `batch_shape x p x 2` long indices (`p x 2` is broadcast).
            generator: The random generator (one `batch_shape x p x 2` block of
                uniforms per call: a batched call equals a loop over runs).

        Returns:
            ``(comparisons, answers)``: `batch_shape x p x 2` rows ``[winner, loser]``
            (a tie in the asked order) and `batch_shape x p` long
            :class:`~prefopt.data.AnswerType` values: ``TIE``, and ``STRICT`` (no
            ``grade_cut``) or ``SLIGHT`` / ``CLEAR``.
        """
        values = self._check_values(values)
        pairs = self._check_pairs(pairs, values)
        batch = values.shape[:-1]
        pairs = pairs.expand(*batch, *pairs.shape[-2:])
        delta = values.gather(-1, pairs[..., 0]) - values.gather(-1, pairs[..., 1])
        u = prand((*pairs.shape[:-1], 2), generator, dtype=values.dtype)
        y = self.perceived_difference(delta, u[..., 0])
        y = torch.where(y == 0, u[..., 1] - 0.5, y)  # an exact 0 outside a band: a coin
        tie = y.abs() <= self.band
        first = y > 0
        oriented = torch.where((first | tie).unsqueeze(-1), pairs, pairs.flip(-1))
        strict = torch.full_like(pairs[..., 0], int(AnswerType.STRICT))
        if self.grade_cut is not None:
            strict = torch.where(
                y.abs() > self.grade_cut, int(AnswerType.CLEAR), int(AnswerType.SLIGHT)
            )
        answers = torch.where(tie, int(AnswerType.TIE), strict)
        return oriented, answers

    def label_values(self, values: Tensor, *, generator: GeneratorLike = None) -> Tensor:
        r"""Ordinal labels ``0 .. K - 1`` of items with utilities ``values``.

        Args:
            values: `batch_shape x k` utilities.
            generator: The random generator (one `batch_shape x k` block of normals).

        Returns:
            `batch_shape x k` long levels.

        Raises:
            UnsupportedError: If the user has no ``label_thresholds``.
        """
        if self.label_thresholds is None:
            raise UnsupportedError("this SimulatedUser has no label_thresholds")
        values = self._check_values(values)
        u = prand(values.shape, generator, dtype=values.dtype).clamp(1e-300, 1.0 - 1e-16)
        y = values + self.label_noise * torch.special.ndtri(u)
        b = self.label_thresholds.to(y)
        return (y.unsqueeze(-1) > b).sum(-1)

    @staticmethod
    def _check_values(values: Tensor) -> Tensor:
        if not isinstance(values, Tensor) or not values.is_floating_point():
            raise InputDataError("values must be a floating `batch_shape x k` tensor")
        if values.dim() < 1 or values.shape[-1] < 1:
            raise InputDataError(
                f"values must be `batch_shape x k` with k >= 1, got "
                f"{tuple(values.shape)}"
            )
        if not torch.isfinite(values).all():
            raise InputDataError("values contain NaN or inf")
        if values.dtype != torch.float64:
            warnings.warn(
                f"values have dtype {values.dtype}; prefopt compares in float64",
                InputDataWarning,
                stacklevel=3,
            )
        return values.to(torch.float64)

    @staticmethod
    def _check_pairs(pairs: Tensor, values: Tensor) -> Tensor:
        if not isinstance(pairs, Tensor) or pairs.dtype not in (
            torch.int64,
            torch.int32,
        ):
            raise InputDataError("pairs must be a long `batch_shape x p x 2` tensor")
        if pairs.dim() < 2 or pairs.shape[-1] != 2:
            raise InputDataError(
                f"pairs must be `batch_shape x p x 2`, got {tuple(pairs.shape)}"
            )
        batch = values.shape[:-1]
        if pairs.dim() > 2 and pairs.shape[:-2] != batch:
            raise InputDataError(
                f"pairs batch shape {tuple(pairs.shape[:-2])} must equal the points' "
                f"{tuple(batch)} (or give `p x 2`)"
            )
        k = values.shape[-1]
        if pairs.numel() and (int(pairs.min()) < 0 or int(pairs.max()) >= k):
            raise InputDataError(
                f"pairs must index items in [0, {k}), got [{int(pairs.min())}, "
                f"{int(pairs.max())}]"
            )
        return pairs.long()
