r"""Benchmark utilities: functions a simulated person wants to *maximize*.

Every objective is an :class:`Objective`: calling it on ``batch_shape x d``
float64 points returns the ``batch_shape`` utilities; it knows its ``bounds``
(``2 x d``), its ``dim``, its ``optimal_value`` (and, where known, its
``minimal_value`` and ``optimizer``), and maps values to
:math:`(v - \min f) / (\max f - \min f)` with :meth:`Objective.normalize`.

- :class:`GridObjective`: one or a batch of functions tabulated on a finite grid
  (the CoSpar 2-D set, see :mod:`prefopt.simulation.cospar_2d`; the
  compass-gait cost of transport, :func:`compass_gait_objective`).
- :class:`BoTorchObjective`: any :class:`botorch.test_functions.SyntheticTestFunction`
  (a minimization problem in its standard form) turned into a utility by
  negation; :func:`hartmann` gives Hartmann 3 and 6 this way.
- The random separable polynomials over the exoskeleton box are in
  :mod:`prefopt.simulation.polynomials`.

References: docs/algorithms.md §3.3, §4, §7 (CoSpar, Tucker, Novoseller et al.,
ICRA 2020; LineCoSpar, Tucker, Cheng et al., IROS 2020; the Hartmann tables of
Surjanovic & Bingham's Virtual Library of Simulation Experiments).
"""

from __future__ import annotations

import math
import warnings
from abc import ABC, abstractmethod
from collections.abc import Sequence

import numpy as np
import torch
from botorch.test_functions.synthetic import Hartmann, SyntheticTestFunction
from torch import Tensor

from prefopt.exceptions import InputDataError, InputDataWarning, UnsupportedError
from prefopt.validation import as_finite_tensor, check_count

__all__ = [
    "COMPASS_GAIT_COT_COEFFICIENTS",
    "BoTorchObjective",
    "GridObjective",
    "Objective",
    "compass_gait_cot",
    "compass_gait_objective",
    "hartmann",
    "simulated_compass_gait_objective",
]

_DTYPE = torch.float64
MAX_GRID_POINTS = 1_000_000
"""Most points :func:`compass_gait_objective` tabulates (a billion would take 8 GB)."""
MAX_SIMULATED_POINTS = 1_000
"""Most points :func:`simulated_compass_gait_objective` simulates (seconds each)."""
_NO_BATCH = torch.Size()


def check_points(X: Tensor, dim: int, name: str = "X") -> Tensor:
    """Validate ``batch_shape x d`` points: a finite floating tensor with ``d = dim``.

    Raises:
        InputDataError: On a non-tensor, a non-floating dtype, a wrong last
            dimension or non-finite values.
    """
    if not isinstance(X, Tensor):
        raise InputDataError(f"{name} must be a torch.Tensor, got {type(X).__name__}")
    if not X.is_floating_point():
        raise InputDataError(
            f"{name} must be a floating (float64) tensor, got {X.dtype}"
        )
    if X.dim() < 1 or X.shape[-1] != dim:
        raise InputDataError(
            f"{name} must be `batch_shape x {dim}`, got shape {tuple(X.shape)}"
        )
    if not torch.isfinite(X).all():
        raise InputDataError(f"{name} contains NaN or inf values")
    if X.dtype != _DTYPE:
        warnings.warn(
            f"{name} has dtype {X.dtype}; objectives compute in float64",
            InputDataWarning,
            stacklevel=3,
        )
    return X.to(_DTYPE)


class Objective(ABC):
    r"""A utility to maximize over a box.

    Attributes:
        name: A short name.
        bounds: `2 x d` float64, lower and upper bounds.
        batch_shape: The shape of a batch of functions (``()`` for one function);
            a batched objective is called with points `batch_shape x q x d`.
        optimal_value: The maximum (a float, or a `batch_shape` tensor), or None
            when unknown.
        minimal_value: The minimum used for normalization, or None when unknown.
        optimizer: A maximizer, `d` (or `batch_shape x d`), or None when unknown.
    """

    def __init__(
        self,
        *,
        name: str,
        bounds: Tensor,
        optimal_value: float | Tensor | None,
        minimal_value: float | Tensor | None = None,
        optimizer: Tensor | None = None,
        batch_shape: torch.Size = _NO_BATCH,
    ) -> None:
        bounds = torch.as_tensor(bounds, dtype=_DTYPE)
        if (
            bounds.dim() != 2
            or bounds.shape[0] != 2
            or not (bounds[0] <= bounds[1]).all()
        ):
            raise InputDataError(
                f"bounds must be `2 x d` with lower <= upper, got {tuple(bounds.shape)}"
            )
        self.name = name
        self.bounds = bounds
        self.batch_shape = torch.Size(batch_shape)
        self.optimal_value = optimal_value
        self.minimal_value = minimal_value
        self.optimizer = optimizer

    @property
    def dim(self) -> int:
        """The input dimension ``d``."""
        return self.bounds.shape[-1]

    @abstractmethod
    def evaluate(self, X: Tensor) -> Tensor:
        """Utilities at checked float64 points, `batch_shape x d` -> `batch_shape`."""

    def __call__(self, X: Tensor) -> Tensor:
        r"""Evaluate the utility.

        Args:
            X: `batch_shape x d` points (for a batched objective,
                `batch_shape x q x d` with the objective's ``batch_shape`` first).

        Returns:
            `batch_shape` float64 utilities.

        Raises:
            InputDataError: On points of the wrong dimension or with NaN/inf.
        """
        return self.evaluate(check_points(X, self.dim))

    def normalize(self, values: Tensor) -> Tensor:
        r"""Map values to :math:`(v - \min f) / (\max f - \min f)`.

        Args:
            values: `batch_shape x ...` values (a batched objective's own
                ``batch_shape`` first, e.g. `runs x trials`).

        Returns:
            Normalized values of the same shape (1 at the optimum).

        Raises:
            UnsupportedError: If the minimum is unknown.
        """
        if self.minimal_value is None or self.optimal_value is None:
            raise UnsupportedError(
                f"objective {self.name!r} has no known minimum or maximum; give "
                "minimal_value (and a function with a known optimum)"
            )
        values = torch.as_tensor(values, dtype=_DTYPE)
        lo = torch.as_tensor(self.minimal_value, dtype=_DTYPE)
        hi = torch.as_tensor(self.optimal_value, dtype=_DTYPE)
        if lo.dim() > 0:
            if values.shape[: lo.dim()] != lo.shape:
                raise InputDataError(
                    f"values must start with the objective's batch shape "
                    f"{tuple(lo.shape)}, got {tuple(values.shape)}"
                )
            extra = (1,) * (values.dim() - lo.dim())
            lo, hi = lo.reshape(lo.shape + extra), hi.reshape(hi.shape + extra)
        return (values - lo) / (hi - lo)

    def __repr__(self) -> str:
        batch = f", batch_shape={tuple(self.batch_shape)}" if self.batch_shape else ""
        return f"{type(self).__name__}(name={self.name!r}, dim={self.dim}{batch})"


class GridObjective(Objective):
    r"""One or a batch of functions tabulated on a finite set of grid points.

    Args:
        points: `N x d` grid points.
        values: `batch_shape x N` values (``batch_shape = ()`` for one function).
        gradients: Optional `batch_shape x d x N` gradients at the points.
        grid_shape: Optional per-dimension grid sizes (row-major: point
            ``k`` has multi-index ``unravel_index(k, grid_shape)``).
        name: A short name.
        atol: Tolerance when mapping points to grid indices.
    """

    def __init__(
        self,
        points: Tensor,
        values: Tensor,
        *,
        gradients: Tensor | None = None,
        grid_shape: Sequence[int] | None = None,
        name: str = "grid",
        atol: float = 1e-8,
    ) -> None:
        points = torch.as_tensor(points, dtype=_DTYPE)
        values = torch.as_tensor(values, dtype=_DTYPE)
        if points.dim() != 2 or points.shape[0] < 1:
            raise InputDataError(f"points must be `N x d`, got {tuple(points.shape)}")
        if values.dim() < 1 or values.shape[-1] != points.shape[0]:
            raise InputDataError(
                f"values must be `batch_shape x {points.shape[0]}`, got "
                f"{tuple(values.shape)}"
            )
        if not (torch.isfinite(points).all() and torch.isfinite(values).all()):
            raise InputDataError("points and values must be finite")
        batch_shape = values.shape[:-1]
        if gradients is not None:
            gradients = torch.as_tensor(gradients, dtype=_DTYPE)
            expected = (*batch_shape, points.shape[1], points.shape[0])
            if tuple(gradients.shape) != expected:
                raise InputDataError(
                    f"gradients must be {expected}, got {tuple(gradients.shape)}"
                )
        if grid_shape is not None and math.prod(grid_shape) != points.shape[0]:
            raise InputDataError(
                f"grid_shape {tuple(grid_shape)} does not hold {points.shape[0]} points"
            )
        idx = values.argmax(dim=-1)
        super().__init__(
            name=name,
            bounds=torch.stack([points.amin(0), points.amax(0)]),
            optimal_value=values.amax(-1) if batch_shape else float(values.max()),
            minimal_value=values.amin(-1) if batch_shape else float(values.min()),
            optimizer=points[idx],
            batch_shape=batch_shape,
        )
        self.points = points
        self.values = values
        self.gradients = gradients
        self.grid_shape = tuple(grid_shape) if grid_shape is not None else None
        self.optimizer_index = idx
        self.atol = atol
        self._axes = self._regular_axes()

    def _regular_axes(self) -> list[Tensor] | None:
        """Per-dimension axis values if the points are a row-major meshgrid."""
        if self.grid_shape is None:
            return None
        axes = [torch.unique(self.points[:, j]) for j in range(self.dim)]
        if [len(a) for a in axes] != list(self.grid_shape):
            return None
        mesh = torch.meshgrid(*axes, indexing="ij")
        flat = torch.stack([m.reshape(-1) for m in mesh], dim=-1)  # N x d
        return axes if torch.equal(flat, self.points) else None

    @property
    def num_points(self) -> int:
        """The number of grid points ``N``."""
        return self.points.shape[0]

    def __getitem__(self, index: int | slice | Tensor) -> GridObjective:
        """The sub-batch of functions ``values[index]`` (same grid)."""
        if not self.batch_shape:
            raise UnsupportedError("cannot index an unbatched GridObjective")
        grads = None if self.gradients is None else self.gradients[index]
        return GridObjective(
            self.points,
            self.values[index],
            gradients=grads,
            grid_shape=self.grid_shape,
            name=self.name,
            atol=self.atol,
        )

    def index_of(self, X: Tensor) -> Tensor:
        """Grid indices of points (`batch_shape x d` -> `batch_shape` long).

        Raises:
            InputDataError: If a point is farther than ``atol`` from every grid point.
        """
        X = check_points(X, self.dim)
        flat = X.reshape(-1, self.dim)  # M x d
        if self._axes is not None:  # regular grid: nearest axis value per dimension
            idx = torch.zeros(flat.shape[0], dtype=torch.long)
            for j, ax in enumerate(self._axes):
                pos = torch.searchsorted(ax, flat[:, j].contiguous()).clamp(
                    1, len(ax) - 1
                )
                left = (flat[:, j] - ax[pos - 1]).abs() <= (ax[pos] - flat[:, j]).abs()
                idx = idx * len(ax) + torch.where(left, pos - 1, pos)  # M
            best = (flat - self.points[idx]).norm(dim=-1)  # M
        else:
            dist = torch.cdist(  # M x N
                flat, self.points, compute_mode="donot_use_mm_for_euclid_dist"
            )
            best, idx = dist.min(dim=-1)  # M, M
        if flat.shape[0] and float(best.max()) > self.atol:
            raise InputDataError(
                f"points are not on the grid of {self.name!r} (largest distance "
                f"{float(best.max()):.3g} > atol={self.atol})"
            )
        return idx.reshape(X.shape[:-1])  # batch_shape

    def values_at(self, indices: Tensor) -> Tensor:
        """Values at grid indices.

        Args:
            indices: Long indices, any shape for one function, or
                `batch_shape x q` for a batch of functions.

        Returns:
            Values of the shape of ``indices``.
        """
        if not isinstance(indices, Tensor) or indices.dtype not in (
            torch.int64,
            torch.int32,
        ):
            raise InputDataError("indices must be a long tensor of grid indices")
        if indices.numel() and (
            int(indices.min()) < 0 or int(indices.max()) >= self.num_points
        ):
            raise InputDataError(
                f"indices must lie in [0, {self.num_points}), got "
                f"[{int(indices.min())}, {int(indices.max())}]"
            )
        if not self.batch_shape:
            return self.values[indices.long()]
        nb = len(self.batch_shape)
        if indices.shape[:nb] != self.batch_shape or indices.dim() != nb + 1:
            raise InputDataError(
                f"indices must be `{tuple(self.batch_shape)} x q` for this batched "
                f"objective, got {tuple(indices.shape)}"
            )
        return self.values.gather(-1, indices.long())  # batch_shape x q

    def evaluate(self, X: Tensor) -> Tensor:
        return self.values_at(self.index_of(X))


class BoTorchObjective(Objective):
    r"""A BoTorch synthetic test function as a utility to maximize.

    Most of BoTorch's functions are minimization problems in their standard form
    (``evaluate_true``): the utility is then :math:`u = -f` and ``optimal_value``
    is :math:`-\min f`. Functions that are maximization problems by default
    (``is_minimization_problem`` false without ``negate``, e.g. ``Cosine8``) are used as they
    are. The function's ``negate`` flag plays no part. Points outside the
    function's bounds raise :class:`~prefopt.exceptions.InputDataError`.

    Args:
        function: The test function (noise is never added).
        name: A short name (default: the class name, lower case).
        minimal_value: The minimum of the utility over the box, if known (for
            :meth:`normalize`).
    """

    def __init__(
        self,
        function: SyntheticTestFunction,
        *,
        name: str | None = None,
        minimal_value: float | None = None,
    ) -> None:
        if not isinstance(function, SyntheticTestFunction):
            raise InputDataError(
                f"function must be a botorch SyntheticTestFunction, got "
                f"{type(function).__name__}"
            )
        # the standard form (negate undone) through BoTorch's public properties
        negate = bool(getattr(function, "negate", False))
        sign = -1.0 if function.is_minimization_problem != negate else 1.0
        try:
            opt: float | None = (-1.0 if negate else 1.0) * float(function.optimal_value)
        except NotImplementedError:
            opt = None
        try:
            optimizer = torch.as_tensor(function.optimizers)[0].to(_DTYPE).clone()
        except (NotImplementedError, AttributeError, TypeError):
            optimizer = None
        super().__init__(
            name=name or type(function).__name__.lower(),
            bounds=torch.as_tensor(function.bounds).to(_DTYPE),
            optimal_value=None if opt is None else sign * float(opt),
            minimal_value=minimal_value,
            optimizer=optimizer,
        )
        self.function = function.to(_DTYPE)
        self.sign = sign

    def evaluate(self, X: Tensor) -> Tensor:
        lb, ub = self.bounds
        tol = 1e-12 * (ub - lb)
        outside = (X < lb - tol) | (X > ub + tol)  # noqa: SIM300
        if bool(outside.any()):
            raise InputDataError(
                f"{self.name} is defined on its bounds {self.bounds.tolist()}; got points outside"
            )
        return self.sign * self.function.evaluate_true(X)


def hartmann(dim: int = 6) -> BoTorchObjective:
    r"""Hartmann 3 or 6, negated to be maximized (docs/algorithms.md §7.2).

    :math:`u(x) = \sum_{i=1}^4 \alpha_i \exp(-\sum_j A_{ij}(x_j - P_{ij})^2)` on
    :math:`[0, 1]^d` with the standard tables (BoTorch's; H3 with
    :math:`P_{31} = 0.1091`). Maxima 3.86278 (H3) and 3.32237 (H6). The minimum
    is taken as 0 (the utility is positive and nearly 0 far from the
    :math:`P_i`), so :meth:`~Objective.normalize` is :math:`u / u_{\max}`, the
    normalization of LineCoSpar's studies.
    """
    if dim not in (3, 6):
        raise InputDataError(f"hartmann is defined here for dim 3 or 6, got {dim}")
    obj = BoTorchObjective(Hartmann(dim=dim), name=f"hartmann{dim}", minimal_value=0.0)
    # BoTorch keeps the tables in float32 (1.2 is 1.2000000477): back to the decimal
    # literals, each the shortest decimal that rounds to its float32 value
    for name in ("ALPHA", "A", "P"):
        table = getattr(obj.function, name)
        exact = [float(str(np.float32(v))) for v in table.reshape(-1).tolist()]
        setattr(obj.function, name, torch.tensor(exact, dtype=_DTYPE).reshape(table.shape))
    return obj


COMPASS_GAIT_COT_COEFFICIENTS = (
    -660.1898,
    556.5202,
    -186.4672,
    34.1877,
    -3.4090,
    0.1602,
)
"""The compass-gait COT polynomial in step length (m), highest power first (§4)."""


COMPASS_GAIT_STEP_RANGE = (0.0, 0.3)
"""Step lengths (m) :func:`compass_gait_cot` takes: the quintic is a fit on
``[0.08, 0.18]``; it stays positive up to its real root near 0.366 m and turns
negative (and then overflows) beyond, where it is no cost of transport."""


def compass_gait_cot(step_length: Tensor) -> Tensor:
    """The compass-gait cost of transport (J·s/m) at step lengths (m), elementwise.

    Args:
        step_length: Step lengths in :data:`COMPASS_GAIT_STEP_RANGE` (any shape;
            array-likes are converted).

    Returns:
        The polynomial's values, of the same shape (positive).

    Raises:
        InputDataError: On non-numbers, NaN or infinity, or step lengths outside
            :data:`COMPASS_GAIT_STEP_RANGE`.
    """
    x = as_finite_tensor(step_length, "step_length").to(_DTYPE)
    lo, hi = COMPASS_GAIT_STEP_RANGE
    outside = (x < lo) | (x > hi)
    if bool(outside.any()):
        raise InputDataError(
            f"step_length must be in [{lo}, {hi}] m (the COT polynomial is fitted on "
            f"[0.08, 0.18] and is not a cost beyond), got {int(outside.sum())} of {x.numel()} "
            f"values outside, e.g. {float(x[outside].reshape(-1)[0])}"
        )
    out = torch.zeros_like(x)
    for c in COMPASS_GAIT_COT_COEFFICIENTS:
        out = out * x + c
    return out


def compass_gait_objective(num_points: int = 24) -> GridObjective:
    """The compass-gait benchmark: utility ``-COT`` on ``linspace(0.08, 0.18, 24)``.

    The grid optimum is index 12 (0.1322 m, COT 0.01953).

    Args:
        num_points: Grid points, an int in ``[2, MAX_GRID_POINTS]``.

    Raises:
        InputDataError: On another type or a count outside that range.
    """
    num_points = check_count(num_points, "num_points", 2)
    if num_points > MAX_GRID_POINTS:
        raise InputDataError(
            f"num_points must be at most {MAX_GRID_POINTS} (a 1-D grid of step lengths), "
            f"got {num_points}"
        )
    x = torch.linspace(0.08, 0.18, num_points, dtype=_DTYPE).unsqueeze(-1)  # N x 1
    return GridObjective(
        x, -compass_gait_cot(x[:, 0]), grid_shape=(num_points,), name="compass_gait"
    )


def simulated_compass_gait_objective(
    num_points: int = 24, alpha_range: tuple[float, float] = (0.19, 0.28)
) -> GridObjective:
    """The compass gait simulated instead of fitted: utility ``-COT`` per step length.

    Each grid point is the periodic gait of the hip-actuated compass-gait biped
    (:class:`prefopt.robots.CompassGait`, Goswami's parameters on a 3 degree
    slope) that strikes at half inter-leg angle ``alpha`` in
    ``linspace(*alpha_range, num_points)``; its coordinate is the simulated step
    length (m) and its value minus the hip-work cost of transport. Over the
    default range the cost is U-shaped in step length. Needs
    ``prefopt[robots]``; each point simulates a few steps (seconds).

    Raises:
        InputDataError: On fewer than 2 or more than ``MAX_SIMULATED_POINTS``
            points or an empty ``alpha_range``.
        ModelFittingError: If a point has no periodic gait.
    """
    if isinstance(num_points, bool) or not isinstance(num_points, int) or num_points < 2:
        raise InputDataError(f"Expected an int num_points >= 2, got {num_points!r}.")
    if num_points > MAX_SIMULATED_POINTS:
        raise InputDataError(
            f"Expected at most {MAX_SIMULATED_POINTS} simulated points (each simulates "
            f"the walker), got {num_points}."
        )
    lo, hi = (float(a) for a in alpha_range)
    if not lo < hi:
        raise InputDataError(f"Expected alpha_range (lo, hi) with lo < hi, got {alpha_range}.")
    from prefopt.robots.compass_gait import CompassGait

    rows = [
        CompassGait(alpha=float(a)).cost_of_transport()
        for a in torch.linspace(lo, hi, num_points, dtype=_DTYPE)
    ]
    x = torch.tensor([[r["step_length"]] for r in rows], dtype=_DTYPE)  # N x 1
    cot = torch.tensor([r["cot"] for r in rows], dtype=_DTYPE)
    return GridObjective(x, -cot, grid_shape=(num_points,), name="compass_gait_simulated")
