r"""Simulated preferences between trajectories (the noise models of the DPS reference).

Given the returns :math:`R_1, R_2` of two trajectories, the probability that the
second is preferred is

- ``logistic`` (slope :math:`\beta`): :math:`1 / (1 + e^{-\beta (R_2 - R_1)})`;
- ``linear`` (slope :math:`\beta`):
  :math:`\mathrm{clip}(0.5 + \beta (R_2 - R_1), 0, 1)`;
- ``deterministic``: 1 if :math:`R_2 > R_1`, 0 if :math:`R_2 < R_1`, and a tie
  (no preference, no utility update) if they are equal.

Specs are written ``"logistic:1"``, ``"linear:0.01"``, ``"deterministic"``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from prefopt.exceptions import InputDataError

__all__ = ["NOISE_KINDS", "PreferenceNoise", "parse_noise"]

NOISE_KINDS = ("logistic", "linear", "deterministic")
_TIE_TOL = 1e-9


@dataclass(frozen=True)
class PreferenceNoise:
    """A simulated user's noise model.

    Attributes:
        kind: ``'logistic'``, ``'linear'`` or ``'deterministic'``.
        slope: The slope :math:`\\beta > 0` (unused when deterministic).
    """

    kind: str = "logistic"
    slope: float = 1.0

    def __post_init__(self) -> None:
        if self.kind not in NOISE_KINDS:
            raise InputDataError(f"unknown noise kind {self.kind!r}; expected one of {NOISE_KINDS}")
        if not (math.isfinite(self.slope) and self.slope > 0):
            raise InputDataError(f"noise slope must be positive and finite, got {self.slope}")

    def __str__(self) -> str:
        if self.kind == "deterministic":
            return "deterministic"
        return f"{self.kind}:{self.slope:g}"

    def prob_second(self, first: Tensor, second: Tensor) -> Tensor:
        """Probability that the second trajectory is preferred (0.5 on ties)."""
        diff = second - first
        if self.kind == "logistic":
            return torch.sigmoid(self.slope * diff)
        if self.kind == "linear":
            return (0.5 + self.slope * diff).clamp(0.0, 1.0)
        tie = self.ties(first, second)
        return torch.where(tie, 0.5, (diff > 0).to(diff.dtype))

    def ties(self, first: Tensor, second: Tensor) -> Tensor:
        """Ties (only the deterministic model has them): `batch_shape` bool."""
        if self.kind != "deterministic":
            return torch.zeros(first.shape, dtype=torch.bool)
        scale = torch.maximum(first.abs(), second.abs()).clamp_min(1.0)
        return (second - first).abs() <= _TIE_TOL * scale

    def sample(self, first: Tensor, second: Tensor, uniform: Tensor) -> tuple[Tensor, Tensor]:
        """Draw preferences.

        Args:
            first: `batch_shape` returns of the first trajectories.
            second: `batch_shape` returns of the second trajectories.
            uniform: `batch_shape` uniforms on ``[0, 1)``.

        Returns:
            ``(second_wins, tie)``: two `batch_shape` bool tensors.
        """
        tie = self.ties(first, second)
        second_wins = (uniform < self.prob_second(first, second)) & ~tie
        return second_wins, tie


def parse_noise(spec: str | PreferenceNoise) -> PreferenceNoise:
    """Parse ``"logistic:1"``, ``"linear:0.01"`` or ``"deterministic"``.

    Args:
        spec: The spec (a :class:`PreferenceNoise` is returned unchanged).

    Returns:
        The noise model.

    Raises:
        InputDataError: On an unknown kind or a bad slope.
    """
    if isinstance(spec, PreferenceNoise):
        return spec
    if not isinstance(spec, str):
        raise InputDataError(f"noise spec must be a string, got {type(spec).__name__}")
    kind, _, value = spec.strip().partition(":")
    kind = kind.strip().lower()
    if kind == "deterministic":
        if value:
            raise InputDataError(f"deterministic noise takes no slope, got {spec!r}")
        return PreferenceNoise("deterministic", 1.0)
    if kind not in NOISE_KINDS:
        raise InputDataError(
            f"unknown noise {spec!r}; expected 'logistic:SLOPE', 'linear:SLOPE' or 'deterministic'"
        )
    if not value:
        raise InputDataError(f"noise {spec!r} needs a slope, e.g. '{kind}:1'")
    try:
        slope = float(value)
    except ValueError as err:
        raise InputDataError(f"noise slope must be a number, got {value!r}") from err
    return PreferenceNoise(kind, slope)
