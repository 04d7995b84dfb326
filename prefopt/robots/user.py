r"""A simulated exoskeleton user: a hidden utility over the six gait parameters.

The utility of a gait (normalized parameters ``x`` in ``[0, 1]^6``, snapped to
the study grid, so evaluations are cached by grid index) is

.. math::

    u(x) = -\sum_i w_i (x_i - p_i)^2
           - w_{cot} \frac{\mathrm{COT}(x) - \mathrm{COT}_0}{\mathrm{COT}_0}
           + w_{zmp} \frac{m_{zmp}(x)}{0.05\,\mathrm{m}}
           - 5 \sum_j \max(0, -m_j(x) / s_j),

with the subject's preferred gait ``p`` (uniform in ``[0.15, 0.85]^6``),
sensitivities ``w`` (uniform in ``[0.5, 2]``, doubled for step length and
duration, which the thesis' subjects disagreed on most), effort and stability
weights ``w_cot``, ``w_zmp`` all drawn from the subject's seed. COT and the
margins ``m_j`` come from :class:`~prefopt.robots.evaluation.GaitEvaluator`
(``COT_0`` is the nominal gait's COT); infeasible gaits are penalized, never
raised. Higher is better; values are ``O(1)``.

**True optimum** (:meth:`ExoskeletonUtility.optimum`): the 162,000-point grid is
too large to evaluate with Pinocchio, so the physics terms are evaluated on a
coarse sub-lattice of the grid and interpolated multilinearly (a cheap
surrogate); the preference term is exact and separable. The surrogate utility
is maximized over the full grid, its ``top_k`` points are evaluated exactly,
and a greedy hill-climb over grid neighbours (``+-1`` index per parameter,
exact evaluations) refines the best. The result is a local optimum of the exact
utility that the coarse surrogate ranks near the top; with the default lattice
it costs a few hundred gait evaluations (about a second).
Given a file of ``prefopt gait lattice`` (every gait of the grid evaluated
once), ``optimum(lattice_file=...)`` is instead the exact global optimum;
:attr:`ExoskeletonUtility.optimum_source` says which was used.
"""

from __future__ import annotations

import itertools
from pathlib import Path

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

__all__ = ["ExoskeletonUtility"]

# scales of the margins in the infeasibility penalty (evaluation.MARGIN_NAMES)
_MARGIN_SCALES = {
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
        draws = torch.rand(14, generator=generator, dtype=torch.float64)
        self.preferred = 0.15 + 0.7 * draws[:6]
        weights = 0.5 + 1.5 * draws[6:12]
        weights[:2] *= 2.0
        self.weights = weights
        self.cot_weight = float(0.5 + draws[12])
        self.zmp_weight = float(0.1 + 0.4 * draws[13])
        self.bounds = torch.stack(
            [torch.zeros(6, dtype=torch.float64), torch.ones(6, dtype=torch.float64)]
        )
        self.batch_shape = torch.Size([])
        self.evaluator = evaluator or GaitEvaluator(build_exoskeleton())
        self._cache: dict[tuple[int, ...], GaitEvaluation] = {}
        self._physics_cache: dict[tuple[int, ...], float] = {}
        self.cot_nominal = self.evaluate(GaitParameters.nominal()).cot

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

    def _physics(self, key: tuple[int, ...]) -> float:
        if key not in self._physics_cache:
            params = GaitParameters.from_tensor(grid_values(torch.tensor([key]))[0])
            ev = self.evaluate(params)
            penalty = sum(
                max(0.0, -ev.margins[n] / s) for n, s in _MARGIN_SCALES.items()
            )
            value = (
                -self.cot_weight * (ev.cot - self.cot_nominal) / self.cot_nominal
                + self.zmp_weight * max(ev.margins["zmp"], 0.0) / 0.05
                - 5.0 * penalty
            )
            self._physics_cache[key] = value if np.isfinite(value) else -1e3
        return self._physics_cache[key]

    def _preference(self, x: Tensor) -> Tensor:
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
        pref = self._preference(indices_to_normalized(flat))
        return (pref + physics).reshape(k.shape[:-1])

    def optimum(
        self,
        *,
        coarse_levels: tuple[int, ...] = (3, 3, 2, 2, 2, 2),
        top_k: int = 20,
        lattice_file: str | Path | None = None,
    ) -> tuple[Tensor, float]:
        """The subject's best gait on the study grid (see the module docstring).

        :attr:`optimum_source` says which way it was found.

        Args:
            coarse_levels: Lattice points per parameter for the surrogate.
            top_k: Surrogate-best grid points evaluated exactly.
            lattice_file: A file of ``prefopt gait lattice``: the exact optimum over
                its gaits (of the whole grid: the global optimum), instead of
                the surrogate and the hill climb.

        Returns:
            ``(x_star, u_star)``: ``6`` normalized grid point and its utility.
        """
        if lattice_file is not None:
            from prefopt.robots.lattice import lattice_optimum

            x_lattice, u_lattice, self.optimum_source = lattice_optimum(self, lattice_file)
            return x_lattice, u_lattice
        if len(coarse_levels) != 6 or min(coarse_levels) < 1:
            raise InputDataError(
                f"Expected 6 positive coarse_levels, got {tuple(coarse_levels)}."
            )
        nodes = [
            np.unique(np.round(np.linspace(0, n - 1, min(c, n))).astype(int))
            for n, c in zip(GAIT_GRID_SIZES, coarse_levels, strict=True)
        ]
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
        x_star = indices_to_normalized(torch.tensor(best_key))
        self.optimum_source = "coarse lattice surrogate + hill climb (a local optimum)"
        return x_star, best_u

    def _exact(self, key: tuple[int, ...]) -> float:
        x = indices_to_normalized(torch.tensor(key))
        return float(self._preference(x)) + self._physics(key)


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
