r"""The six exoskeleton gait parameters, their bounds and discretization.

Bounds and steps are those of the deployed LineCoSpar exoskeleton study
(Tucker et al., "Human Preference-Based Learning for High-dimensional
Optimization of Exoskeleton Walking Gaits", IROS 2020; see
``docs/algorithms.md`` §3.4). The grid of each parameter is ``lower + k * step`` for
``k = 0 .. n - 1`` with ``n = floor((upper - lower) / step) + 1``, which gives
15 · 10 · 6 · 5 · 6 · 6 = 162,000 gaits. Angles are in degrees here and in
radians inside the generator.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import astuple, dataclass, fields

import numpy as np
import torch
from torch import Tensor

from prefopt.exceptions import InputDataError, InputDataWarning

__all__ = [
    "GAIT_BOUNDS",
    "GAIT_GRID_SIZES",
    "GAIT_PARAMETER_NAMES",
    "GAIT_STEPS",
    "GaitParameters",
    "grid_indices",
    "grid_values",
    "indices_to_normalized",
    "normalized_to_indices",
    "snap_normalized",
]

#: Field names, in tensor order.
GAIT_PARAMETER_NAMES = (
    "step_length",
    "step_duration",
    "step_width",
    "max_foot_clearance",
    "pelvis_roll",
    "pelvis_pitch",
)
#: ``2 x 6`` lower and upper bounds (m, s, m, m, deg, deg).
GAIT_BOUNDS = torch.tensor(
    [
        [0.08, 0.85, 0.25, 0.065, 5.0, 10.0],
        [0.18, 1.15, 0.30, 0.075, 10.0, 15.0],
    ],
    dtype=torch.float64,
)
#: ``6`` discretization steps.
GAIT_STEPS = torch.tensor([0.0071, 0.0333, 0.01, 0.0025, 1.0, 1.0], dtype=torch.float64)
#: Number of grid values per parameter: ``(15, 10, 6, 5, 6, 6)``.
GAIT_GRID_SIZES = tuple(
    math.floor(float((GAIT_BOUNDS[1, i] - GAIT_BOUNDS[0, i]) / GAIT_STEPS[i]) + 1e-6)
    + 1
    for i in range(6)
)
_TOL = 1e-6


def _as_gait_tensor(x: Tensor | object, name: str) -> Tensor:
    if not isinstance(x, Tensor):
        x = torch.as_tensor(x, dtype=torch.float64)
    if x.dtype == torch.float32:
        warnings.warn(
            f"{name} is float32; converting to float64.", InputDataWarning, stacklevel=3
        )
    x = x.to(torch.float64)
    if x.shape != (6,):
        raise InputDataError(
            f"Expected {name} of shape (6,) "
            f"({', '.join(GAIT_PARAMETER_NAMES)}), got {tuple(x.shape)}."
        )
    if not torch.isfinite(x).all():
        raise InputDataError(f"Expected finite {name}, got {x.tolist()}.")
    return x


@dataclass(frozen=True)
class GaitParameters:
    """One exoskeleton gait, validated against :data:`GAIT_BOUNDS`.

    Args:
        step_length: Distance between consecutive foot placements (m).
        step_duration: Duration of one step (s).
        step_width: Lateral distance between the foot centres (m).
        max_foot_clearance: Peak swing-foot height (m).
        pelvis_roll: Peak pelvis roll amplitude (deg).
        pelvis_pitch: Constant forward pelvis pitch (deg).

    Raises:
        InputDataError: If a value is not finite or lies outside its bounds.
    """

    step_length: float = 0.1297
    step_duration: float = 1.0165
    step_width: float = 0.28
    max_foot_clearance: float = 0.07
    pelvis_roll: float = 7.0
    pelvis_pitch: float = 12.0

    def __post_init__(self) -> None:
        for i, f in enumerate(fields(self)):
            value = getattr(self, f.name)
            # numpy scalars count (e.g. GaitParameters(*float32_array)); bools do not
            if isinstance(value, bool | np.bool_) or not isinstance(
                value, int | float | np.integer | np.floating
            ):
                raise InputDataError(
                    f"Expected a real number for {f.name}, got {type(value).__name__}."
                )
            value = float(value)
            object.__setattr__(self, f.name, value)
            lo, hi = float(GAIT_BOUNDS[0, i]), float(GAIT_BOUNDS[1, i])
            if not math.isfinite(value):
                raise InputDataError(f"Expected a finite {f.name}, got {value}.")
            slack = _TOL * (hi - lo)  # absorbs float32 round-off at the bounds
            if not lo - slack <= value <= hi + slack:
                raise InputDataError(f"Expected {f.name} in [{lo}, {hi}], got {value}.")
            object.__setattr__(self, f.name, min(max(value, lo), hi))

    @classmethod
    def outside_study_box(cls, **values: float) -> GaitParameters:
        """Parameters that may lie outside :data:`GAIT_BOUNDS` (physics sweeps).

        Missing fields take the nominal values. Each value must be finite and
        positive; the study's bounds are not enforced, so the gait generator
        can be probed beyond the box (e.g. step-length sweeps at a fixed speed).

        Raises:
            InputDataError: On an unknown name or a non-finite or non-positive
                value.
        """
        unknown = set(values) - set(GAIT_PARAMETER_NAMES)
        if unknown:
            raise InputDataError(
                f"Unknown gait parameters {sorted(unknown)}; expected a subset of "
                f"{list(GAIT_PARAMETER_NAMES)}."
            )
        params = object.__new__(cls)
        nominal = cls.nominal()
        for name in GAIT_PARAMETER_NAMES:
            value = float(values.get(name, getattr(nominal, name)))
            if not (math.isfinite(value) and value > 0):
                raise InputDataError(f"Expected a finite positive {name}, got {value}.")
            object.__setattr__(params, name, value)
        return params

    @classmethod
    def nominal(cls) -> GaitParameters:
        """The grid point nearest the centre of the box."""
        return cls.from_normalized(torch.full((6,), 0.5, dtype=torch.float64))

    def to_tensor(self) -> Tensor:
        """The parameters in physical units, shape ``6`` (float64)."""
        return torch.tensor(astuple(self), dtype=torch.float64)

    @classmethod
    def from_tensor(cls, x: Tensor) -> GaitParameters:
        """Build from a ``6`` tensor in physical units (validated)."""
        x = _as_gait_tensor(x, "gait parameters")
        return cls(*(float(v) for v in x))

    def to_normalized(self) -> Tensor:
        """The parameters mapped affinely to ``[0, 1]^6``, shape ``6``."""
        lo, hi = GAIT_BOUNDS
        return (self.to_tensor() - lo) / (hi - lo)

    @classmethod
    def from_normalized(cls, x: Tensor, *, snap: bool = True) -> GaitParameters:
        """Build from a normalized ``6`` tensor in ``[0, 1]^6``.

        Args:
            x: Normalized parameters, shape ``6``.
            snap: Round to the nearest grid point (default).

        Raises:
            InputDataError: On a wrong shape, non-finite or out-of-range input.
        """
        x = _as_gait_tensor(x, "normalized gait parameters")
        if ((x < -_TOL) | (x > 1 + _TOL)).any():
            raise InputDataError(f"Expected values in [0, 1], got {x.tolist()}.")
        lo, hi = GAIT_BOUNDS
        params = cls.from_tensor(lo + x.clamp(0, 1) * (hi - lo))
        return params.snap() if snap else params

    def grid_index(self) -> tuple[int, ...]:
        """Index of the nearest grid point, one integer per parameter."""
        return tuple(int(i) for i in grid_indices(self.to_tensor().unsqueeze(0))[0])

    def snap(self) -> GaitParameters:
        """The nearest point of the discretization grid."""
        return GaitParameters.from_tensor(
            grid_values(grid_indices(self.to_tensor().unsqueeze(0)))[0]
        )


def grid_indices(x: Tensor) -> Tensor:
    """Nearest grid indices of physical parameters.

    Args:
        x: ``batch x 6`` parameters in physical units.

    Returns:
        ``batch x 6`` long tensor of indices, clamped to the grid.
    """
    sizes = torch.tensor(GAIT_GRID_SIZES)
    k = torch.round((x - GAIT_BOUNDS[0]) / GAIT_STEPS).long()
    return torch.minimum(k.clamp_min(0), sizes - 1)


def grid_values(k: Tensor) -> Tensor:
    """Physical parameters of grid indices, ``batch x 6`` -> ``batch x 6``."""
    return GAIT_BOUNDS[0] + k.to(torch.float64) * GAIT_STEPS


def normalized_to_indices(X: Tensor) -> Tensor:
    """Nearest grid indices of normalized parameters.

    Args:
        X: ``batch_shape x 6`` normalized parameters in ``[0, 1]``.

    Returns:
        ``batch_shape x 6`` long tensor of grid indices.

    Raises:
        InputDataError: On a wrong last dimension, NaN/inf or values outside
            ``[0, 1]``.
    """
    if not isinstance(X, Tensor):
        raise InputDataError(f"Expected a tensor, got {type(X).__name__}.")
    if X.dim() == 0 or X.shape[-1] != 6:
        raise InputDataError(
            f"Expected normalized gait parameters of shape batch x 6, "
            f"got {tuple(X.shape)}."
        )
    if X.dtype == torch.float32:
        warnings.warn(
            "Gait parameters are float32; converting to float64.",
            InputDataWarning,
            stacklevel=3,
        )
    X = X.to(torch.float64)
    if not torch.isfinite(X).all():
        raise InputDataError("Expected finite normalized gait parameters, got NaN/inf.")
    if ((X < -_TOL) | (X > 1 + _TOL)).any():
        raise InputDataError(
            f"Expected normalized gait parameters in [0, 1], got values in "
            f"[{X.min().item():.4g}, {X.max().item():.4g}]."
        )
    lo, hi = GAIT_BOUNDS
    flat = grid_indices((lo + X.clamp(0, 1) * (hi - lo)).reshape(-1, 6))
    return flat.reshape(X.shape)


def indices_to_normalized(k: Tensor) -> Tensor:
    """Normalized parameters of grid indices, ``batch_shape x 6``.

    Raises:
        InputDataError: On a last dimension other than 6 or indices off the grid.
    """
    if not isinstance(k, Tensor) or k.dim() < 1 or k.shape[-1] != 6:
        shape = tuple(k.shape) if isinstance(k, Tensor) else type(k).__name__
        raise InputDataError(f"Expected grid indices `batch_shape x 6`, got {shape}.")
    sizes = torch.tensor(GAIT_GRID_SIZES)
    if k.is_floating_point() or bool(((k < 0) | (k >= sizes)).any()):
        raise InputDataError(
            f"Expected integer grid indices in [0, {list(GAIT_GRID_SIZES)}) per parameter."
        )
    lo, hi = GAIT_BOUNDS
    return (grid_values(k.reshape(-1, 6)).reshape(k.shape) - lo) / (hi - lo)


def snap_normalized(X: Tensor) -> Tensor:
    """Round normalized parameters ``batch_shape x 6`` to the nearest grid point."""
    return indices_to_normalized(normalized_to_indices(X))
