r"""A simulated exoskeleton user: a hidden utility over the six gait parameters.

The utility of a gait (normalized parameters ``x`` in ``[0, 1]^6``, snapped to
the study grid, so evaluations are cached by grid index) is a seeded personal
preference plus what the wearer feels of the physics
(:class:`~prefopt.robots.evaluation.GaitEvaluator`):

.. math::

    u(x) = -\sum_i w_i (x_i - p_i)^2
           - w_{cot} \frac{\mathrm{COT}(x) - \mathrm{COT}_0}{\mathrm{COT}_0}
           - w_{c} \frac{E_c(x) - E_{c,0}}{E_{c,0}}
           + w_{zmp} \frac{\max(\min(m_{zmp}(x), 0.05), 0)}{0.05\,\mathrm{m}}
           + w_{\tau} \frac{\max(\min(m_\tau(x), 0.3), 0)}{0.3}
           - 5 \sum_j \max(0, -m_j(x) / s_j),

* **preference**: the subject's preferred gait ``p`` (uniform in
  ``[0.15, 0.85]^6``) and sensitivities ``w`` (uniform in ``[0.5, 2]``, doubled
  for step length and duration, which the thesis' subjects disagreed on most);
* **effort**: the relative cost of transport (``COT_0`` of the nominal gait);
* **impact**: the relative collision energy of the heel strike ``E_c`` (the jolt
  felt at every step; ``E_c0`` nominal). Relative, like the effort term, is a
  modelling choice: the subject feels a jolt against the one it is used to,
  not its size in joules (a small ``E_c`` still weighs as much as its ratio);
* **stability**: the ZMP margin, saturating at 5 cm (and at 0: a violated
  margin counts in the infeasibility term instead);
* **actuator reserve**: the torque margin against the device's torque-speed
  envelope, saturating at 30 % and at 0 (a device near its limits tracks
  poorly);
* **infeasibility**: a penalty on every violated margin ``m_j`` (scales ``s_j``).

All weights (``w_cot`` in ``[0.5, 1.5]``, ``w_c`` in ``[0.05, 0.25]``,
``w_zmp`` in ``[0.1, 0.5]``, ``w_tau`` in ``[0.1, 0.5]``) are drawn from the
subject's seed. Infeasible gaits are penalized, never raised. Higher is
better; values are ``O(1)``. :meth:`ExoskeletonUtility.physics_term` computes
the physics part from stored metrics (:meth:`ExoskeletonUtility.utility_of` the
whole utility of one stored gait), so a table of evaluated gaits gives the same
utilities without re-running Pinocchio.

**Optimum** (:meth:`ExoskeletonUtility.optimum`): a :class:`SubjectOptimum`
whose ``source`` says how it was found. The exact one is the best of the
162,000 gaits of the study grid, scored by the subject from a lattice file
(:mod:`prefopt.robots.lattice`: every gait's physics evaluated once; the
subject's preference terms are applied to it, so one file serves every seeded
subject of the same wearer, device and evaluator). ``prefopt gait lattice``
writes it to the default cache (:mod:`prefopt.robots.lattice_cache`, named
by a key of the physics); by default (``method="auto"``) the subject uses it
when it is there (``source`` ``"lattice <path> (exact best of the whole
grid)"``) and otherwise falls back to the hill-climb, with a one-time
:class:`~prefopt.robots.lattice_cache.LatticeCacheWarning` saying how to get
the exact one; ``method="exact"`` computes and caches the lattice when it is
missing, ``method="hill_climb"`` always climbs, and ``lattice_file=`` reads a
given file. The hill-climb (``source == "hill_climb"``) evaluates the physics
on a coarse sub-lattice of the grid, interpolates it multilinearly (a cheap
surrogate; the preference term is exact and separable), evaluates the
surrogate's ``top_k`` grid points exactly and climbs over grid neighbours
(``+-1`` index per parameter): a local optimum of the exact utility, not
necessarily the best grid point. :attr:`ExoskeletonUtility.optimum_source`
repeats the source of the last optimum found.
"""

from __future__ import annotations

import itertools
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from prefopt.exceptions import InputDataError
from prefopt.robots.evaluation import GaitEvaluation, GaitEvaluator
from prefopt.robots.gait_parameters import (
    GAIT_GRID_SIZES,
    GaitParameters,
    grid_values,
    indices_to_normalized,
    normalized_to_indices,
)
from prefopt.robots.model import build_exoskeleton

__all__ = ["MARGIN_SCALES", "OPTIMUM_METHODS", "ExoskeletonUtility", "SubjectOptimum"]

#: The ways :meth:`ExoskeletonUtility.optimum` finds the optimum.
OPTIMUM_METHODS = ("auto", "exact", "hill_climb")
#: Cache paths already warned about (the missing-lattice warning is shown once per path).
_WARNED: set[str] = set()

#: Scale of each feasibility margin (evaluation.MARGIN_NAMES) in the infeasibility penalty.
MARGIN_SCALES = {
    "zmp": 0.01,
    "normal_force": 0.1,
    "friction": 0.1,
    "joint_position": 0.05,
    "joint_velocity": 0.1,
    "torque": 0.1,
    "clearance": 0.01,
    "foot_gap": 0.01,
    "ik": 1e-3,
}


class SubjectOptimum(tuple):  # a tuple with attributes (no __slots__)
    """The subject's best gait: unpacks as ``(x_star, u_star)``.

    Attributes:
        x: ``6`` normalized grid point.
        utility: Its utility.
        source: How it was found: ``"hill_climb"`` (a local optimum of the
            exact utility, see the module docstring) or ``"lattice <path>
            (exact best of ...)"``: the exact best gait of that lattice file
            (of the whole grid, or how many of its gaits).
    """

    x: Tensor
    utility: float
    source: str

    def __new__(cls, x: Tensor, utility: float, source: str) -> SubjectOptimum:
        self = super().__new__(cls, (x, float(utility)))
        self.x, self.utility, self.source = x, float(utility), str(source)
        return self

    def __getnewargs__(self) -> tuple[Tensor, float, str]:  # pickling
        return (self.x, self.utility, self.source)


class ExoskeletonUtility:
    """Hidden utility of one simulated exoskeleton user (a seeded subject).

    Use it as the ``utility`` of a ``SimulatedUser``: it maps ``batch_shape x 6``
    normalized gait parameters to ``batch_shape`` utilities.

    Args:
        seed: Subject seed; different seeds prefer different gaits.
        generator: Draw the subject from this generator instead of ``seed``.
        evaluator: Gait evaluator (built for the default exoskeleton if omitted).

    Attributes:
        preferred: ``6`` the subject's preferred normalized gait.
        weights: ``6`` the subject's sensitivity per parameter.
        cot_weight: Weight of the relative COT term.
        zmp_weight: Weight of the ZMP-margin (stability) term.
        impact_weight: Weight of the relative collision-energy term.
        torque_weight: Weight of the actuator-reserve (torque margin) term.
        bounds: ``2 x 6`` the normalized domain ``[0, 1]^6`` (objective-style).
    """

    name = "exoskeleton_user"
    dim = 6
    #: How the last :meth:`optimum` was found (None before the first call).
    optimum_source: str | None = None

    def __init__(
        self,
        seed: int = 0,
        *,
        generator: torch.Generator | None = None,
        evaluator: GaitEvaluator | None = None,
    ) -> None:
        if generator is None:
            generator = torch.Generator().manual_seed(int(seed))
        draws = torch.rand(16, generator=generator, dtype=torch.float64)
        self.preferred = 0.15 + 0.7 * draws[:6]
        weights = 0.5 + 1.5 * draws[6:12]
        weights[:2] *= 2.0
        self.weights = weights
        self.cot_weight = float(0.5 + draws[12])
        self.zmp_weight = float(0.1 + 0.4 * draws[13])
        self.impact_weight = float(0.05 + 0.2 * draws[14])
        self.torque_weight = float(0.1 + 0.4 * draws[15])
        self.bounds = torch.stack(
            [torch.zeros(6, dtype=torch.float64), torch.ones(6, dtype=torch.float64)]
        )
        self.batch_shape = torch.Size([])
        self.evaluator = evaluator or GaitEvaluator(build_exoskeleton())
        self._cache: dict[tuple[int, ...], GaitEvaluation] = {}
        self._physics_cache: dict[tuple[int, ...], float] = {}
        nominal = self.evaluate(GaitParameters.nominal())
        self.cot_nominal = nominal.cot
        self.collision_nominal = float(nominal.metrics()["collision_energy"])

    @property
    def num_evaluations(self) -> int:
        """Number of distinct gaits evaluated with Pinocchio so far."""
        return len(self._cache)

    def evaluate(self, params: GaitParameters) -> GaitEvaluation:
        """Evaluate (and cache) the gait at the grid point nearest ``params``."""
        key = params.grid_index()
        if key not in self._cache:
            snapped = GaitParameters.from_tensor(grid_values(torch.tensor([key]))[0])
            self._cache[key] = self.evaluator.evaluate(snapped)
        return self._cache[key]

    def physics_term(
        self, cot: float, collision_energy: float, margins: Mapping[str, float]
    ) -> float:
        """The physics part of the utility from a gait's metrics.

        Args:
            cot: Cost of transport.
            collision_energy: Heel-strike energy loss per step (J).
            margins: The feasibility margins by name
                (:data:`~prefopt.robots.evaluation.MARGIN_NAMES`).

        Returns:
            The effort, impact, stability, reserve and infeasibility terms
            (module docstring); ``-1e3`` where they are not finite.
        """
        arrays = {name: np.asarray([value], dtype=np.float64) for name, value in margins.items()}
        value = self.physics_terms(np.asarray([cot]), np.asarray([collision_energy]), arrays)
        return float(value[0])

    def physics_terms(
        self, cot: np.ndarray, collision_energy: np.ndarray, margins: Mapping[str, np.ndarray]
    ) -> np.ndarray:
        """:meth:`physics_term` of many gaits at once (e.g. a lattice file's rows).

        Args:
            cot: ``k`` costs of transport.
            collision_energy: ``k`` heel-strike energy losses per step (J).
            margins: ``k`` values of each feasibility margin, by name.

        Returns:
            ``k`` physics terms; ``-1e3`` where they are not finite.
        """
        cot = np.asarray(cot, dtype=np.float64)
        energy = np.asarray(collision_energy, dtype=np.float64)
        penalty = sum(
            np.maximum(0.0, -np.asarray(margins[n], dtype=np.float64) / s)
            for n, s in MARGIN_SCALES.items()
        )
        zmp = np.clip(np.asarray(margins["zmp"], dtype=np.float64), 0.0, 0.05)
        torque = np.clip(np.asarray(margins["torque"], dtype=np.float64), 0.0, 0.3)
        with np.errstate(invalid="ignore", over="ignore"):
            value = (
                -self.cot_weight * (cot - self.cot_nominal) / self.cot_nominal
                - self.impact_weight
                * (energy - self.collision_nominal)
                / max(self.collision_nominal, 1e-9)
                + self.zmp_weight * zmp / 0.05
                + self.torque_weight * torque / 0.3
                - 5.0 * penalty
            )
        return np.where(np.isfinite(value), value, -1e3)

    def utility_of(self, key: Sequence[int], evaluation: GaitEvaluation | Any) -> float:
        """The utility of the grid point ``key`` given its evaluated physics.

        Nothing is simulated or cached: this scores stored physics (a lattice
        row, say) exactly as :meth:`__call__` scores a fresh evaluation.

        Args:
            key: ``6`` grid indices.
            evaluation: Anything with ``cot``, ``margins`` and
                ``metrics()["collision_energy"]``, e.g. a
                :class:`~prefopt.robots.evaluation.GaitEvaluation`.

        Returns:
            The preference plus the physics term (:meth:`physics_term`).
        """
        x = indices_to_normalized(torch.tensor(tuple(key)))
        return float(self.preference(x)) + self._physics_of(evaluation)

    def _physics_of(self, ev: GaitEvaluation | Any) -> float:
        return self.physics_term(ev.cot, ev.metrics()["collision_energy"], ev.margins)

    def _physics(self, key: tuple[int, ...]) -> float:
        if key not in self._physics_cache:
            params = GaitParameters.from_tensor(grid_values(torch.tensor([key]))[0])
            self._physics_cache[key] = self._physics_of(self.evaluate(params))
        return self._physics_cache[key]

    def preference(self, x: Tensor) -> Tensor:
        """The personal-preference part of the utility at ``batch_shape x 6`` normalized gaits."""
        return -((x - self.preferred) ** 2 * self.weights).sum(-1)

    def __call__(self, X: Tensor) -> Tensor:
        """Utility of normalized gaits.

        Args:
            X: ``batch_shape x 6`` normalized gait parameters in ``[0, 1]``.

        Returns:
            ``batch_shape`` utilities (float64; higher is better).

        Raises:
            InputDataError: On a wrong shape, NaN/inf or out-of-range input.
        """
        k = normalized_to_indices(X)  # batch_shape x 6
        flat = k.reshape(-1, 6)
        physics = torch.tensor(
            [self._physics(tuple(int(i) for i in row)) for row in flat],
            dtype=torch.float64,
        )
        pref = self.preference(indices_to_normalized(flat))
        return (pref + physics).reshape(k.shape[:-1])

    def optimum(
        self,
        *,
        method: str = "auto",
        coarse_levels: tuple[int, ...] = (3, 3, 2, 2, 2, 2),
        top_k: int = 20,
        lattice_file: str | Path | None = None,
        workers: int | None = None,
        lattice_levels: Sequence[int] | None = None,
    ) -> SubjectOptimum:
        """The subject's best gait: exact from a lattice, or the surrogate hill-climb.

        See the module docstring. :attr:`optimum_source` repeats the source.

        Args:
            method: ``"auto"``: the exact optimum if the default lattice cache
                of this subject's physics is there, else the hill-climb (with a
                one-time :class:`~prefopt.robots.lattice_cache.LatticeCacheWarning`);
                ``"exact"``: the exact optimum, evaluating and caching the
                lattice first if it is missing (Dask, ``workers`` local
                processes); ``"hill_climb"``: the hill-climb.
            coarse_levels: Lattice points per parameter for the surrogate.
            top_k: Surrogate-best grid points evaluated exactly.
            lattice_file: A file of ``prefopt gait lattice`` for this subject's
                physics: the exact optimum over its gaits, instead of the cache.
            workers: Local worker processes when ``"exact"`` evaluates the
                lattice (default: the machine's cores).
            lattice_levels: The sub-lattice of the cache (see
                :func:`~prefopt.robots.lattice.lattice_indices`); None: the
                whole grid (the exact global optimum).

        Returns:
            A :class:`SubjectOptimum`; it unpacks as ``(x_star, u_star)``: ``6``
            normalized grid point and its utility.

        Raises:
            InputDataError: On an unknown ``method``, bad ``coarse_levels``,
                ``top_k``, ``lattice_levels`` or ``lattice_file``, or
                ``lattice_file`` with ``"hill_climb"``.
            LatticeFileError: If ``lattice_file`` (or, with ``"exact"``, the
                lattice computed) is not the lattice of this subject's physics.
        """
        from prefopt.robots import lattice

        if not isinstance(method, str) or method not in OPTIMUM_METHODS:
            raise InputDataError(f"method must be one of {OPTIMUM_METHODS}, got {method!r}")
        coarse_levels = lattice.check_levels(coarse_levels, "coarse_levels")
        if isinstance(top_k, bool) or not isinstance(top_k, int) or top_k < 1:
            raise InputDataError(f"Expected an integer top_k >= 1, got {top_k!r}.")
        if lattice_levels is not None:
            lattice_levels = lattice.check_levels(lattice_levels)
        if lattice_file is not None and not isinstance(lattice_file, str | Path):
            raise InputDataError(
                f"Expected lattice_file as a path (str or Path), got {type(lattice_file).__name__}."
            )
        found: tuple[Tensor, float, str] | None = None
        reason: str | None = None
        if lattice_file is not None:
            if method == "hill_climb":
                raise InputDataError(
                    "lattice_file gives the exact optimum; drop it or method='hill_climb'"
                )
            found = lattice.lattice_optimum(self, lattice_file)
        elif method == "exact":
            found = lattice.cached_optimum(
                self, levels=lattice_levels, compute=True, workers=workers
            )
        elif method == "auto":
            try:
                found = lattice.cached_optimum(self, levels=lattice_levels)
            except InputDataError as err:  # physics that cannot be keyed: climb
                reason = str(err)
            if found is None:
                self._warn_hill_climb(lattice_levels, reason)
        if found is not None:
            x_star, u_star, self.optimum_source = found
            return SubjectOptimum(x_star, u_star, self.optimum_source)
        best_key, best_u = self._hill_climb(coarse_levels, top_k)
        x_star = indices_to_normalized(torch.tensor(best_key))
        self.optimum_source = "hill_climb"
        return SubjectOptimum(x_star, best_u, "hill_climb")

    def _warn_hill_climb(self, levels: tuple[int, ...] | None, reason: str | None) -> None:
        """Warn once per cache path that the optimum is the hill-climb, and how to get the exact."""
        from prefopt.robots.lattice_cache import (
            LatticeCacheWarning,
            LatticePhysics,
            default_lattice_path,
        )

        if reason is not None:
            where, how = reason, "optimum(method='exact')"
        else:
            physics = LatticePhysics.from_evaluator(self.evaluator)
            path = default_lattice_path(physics, levels)
            where = f"no usable gait lattice is cached for this subject's physics at {path}"
            if physics.config == LatticePhysics.from_evaluator().config:
                flag = "" if levels is None else " --levels " + ",".join(map(str, levels))
                how = f"`prefopt gait lattice{flag}` (or optimum(method='exact'))"
            else:  # the command evaluates the default exoskeleton
                how = "optimum(method='exact') (the subject's evaluator is not the default)"
        if where in _WARNED:
            return
        _WARNED.add(where)
        warnings.warn(
            f"{where}; the optimum is the hill-climb's local optimum (source 'hill_climb'), "
            f"not necessarily the best gait of the grid. Compute the exact one once with {how}.",
            LatticeCacheWarning,
            stacklevel=3,
        )

    def _hill_climb(
        self, coarse_levels: tuple[int, ...], top_k: int
    ) -> tuple[tuple[int, ...], float]:
        """Grid index and utility of the surrogate hill-climb's local optimum."""
        from prefopt.robots.lattice import lattice_axes

        nodes = lattice_axes(coarse_levels)
        lattice = np.array(
            [
                self._physics(key)
                for key in itertools.product(*(n.tolist() for n in nodes))
            ]
        ).reshape([len(n) for n in nodes])
        full = torch.as_tensor(lattice, dtype=torch.float64)
        for d, (n, nd) in enumerate(zip(GAIT_GRID_SIZES, nodes, strict=True)):
            W = torch.as_tensor(_interp_matrix(n, nd))  # n x len(nd)
            full = torch.movedim(torch.tensordot(full, W, dims=([d], [1])), -1, d)
        axes = [_axis_values(d) for d in range(6)]
        pref = torch.zeros(GAIT_GRID_SIZES, dtype=torch.float64)
        for d, ax in enumerate(axes):
            shape = [1] * 6
            shape[d] = -1
            term = -self.weights[d] * (ax - self.preferred[d]) ** 2
            pref = pref + term.reshape(shape)
        surrogate = (pref + full).reshape(-1)
        top = torch.topk(surrogate, min(top_k, surrogate.numel())).indices
        best_key: tuple[int, ...] = tuple(
            int(i) for i in np.unravel_index(int(top[0]), GAIT_GRID_SIZES)
        )
        best_u = -float("inf")
        for flat in top.tolist():
            key = tuple(int(i) for i in np.unravel_index(flat, GAIT_GRID_SIZES))
            u = self._exact(key)
            if u > best_u:
                best_key, best_u = key, u
        improved = True
        while improved:
            improved = False
            for d, step in itertools.product(range(6), (-1, 1)):
                moved = list(best_key)
                moved[d] += step
                if not 0 <= moved[d] < GAIT_GRID_SIZES[d]:
                    continue
                u = self._exact(tuple(moved))
                if u > best_u + 1e-12:
                    best_key, best_u, improved = tuple(moved), u, True
        return best_key, best_u

    def _exact(self, key: tuple[int, ...]) -> float:
        x = indices_to_normalized(torch.tensor(key))
        return float(self.preference(x)) + self._physics(key)


def _axis_values(d: int) -> Tensor:
    """Normalized grid values of parameter ``d`` (``GAIT_GRID_SIZES[d]``)."""
    k = torch.zeros(GAIT_GRID_SIZES[d], 6, dtype=torch.long)
    k[:, d] = torch.arange(GAIT_GRID_SIZES[d])
    return indices_to_normalized(k)[:, d]


def _interp_matrix(n: int, nodes: np.ndarray) -> np.ndarray:
    """``n x len(nodes)`` linear-interpolation weights from lattice nodes to 0..n-1."""
    W = np.zeros((n, nodes.size))
    if nodes.size == 1:
        W[:, 0] = 1.0
        return W
    for i in range(n):
        j = int(np.clip(np.searchsorted(nodes, i, side="right") - 1, 0, nodes.size - 2))
        t = (i - nodes[j]) / (nodes[j + 1] - nodes[j])
        W[i, j], W[i, j + 1] = 1 - t, t
    return W
