r"""Simulated coactive feedback: "this other action would be better than that one".

Each rule looks at executed actions and returns a :class:`CoactiveFeedback`:
for every executed action, possibly a suggested one, recorded as
"suggested ≻ executed" with kind :attr:`ComparisonKind.COACTIVE` (so the
model can give suggestions their own noise). All rules are batched over runs:
rows without feedback are kept and flagged by ``mask`` (weight 0).

- :class:`CoSparGradientFeedback`: the CoSpar 2-D rule (docs/algorithms.md §2.2) on
  a gridded objective, in grid indices.
- :class:`GradientFeedback`: LineCoSpar's Hartmann rule (§3.2), on points.
- :class:`BoxFeedback`: POLAR's rule (§3.2) with linear (not squared) distances.

References: CoSpar (Tucker, Novoseller et al., ICRA 2020, arXiv 1909.12316);
LineCoSpar (Tucker, Cheng, Novoseller et al., IROS 2020, arXiv 2003.06495);
POLAR (Tucker, Li, Yue, Ames, arXiv 2208.04404).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from prefopt.data import ComparisonKind, check_count, check_step
from prefopt.exceptions import InputDataError
from prefopt.random import GeneratorLike
from prefopt.random import rand as prand
from prefopt.random import randint as prandint
from prefopt.simulation.objectives import GridObjective, check_points

__all__ = [
    "BoxFeedback",
    "CoSparGradientFeedback",
    "CoactiveFeedback",
    "GradientFeedback",
    "RandomStepFeedback",
    "gradient_thresholds",
]

_DTYPE = torch.float64


@dataclass(frozen=True)
class CoactiveFeedback:
    r"""Suggestions for `batch_shape x k` executed actions.

    Attributes:
        executed: The executed actions, `batch_shape x k x d` points or
            `batch_shape x k` long grid indices.
        suggested: The suggestions, same shape and dtype (equal to ``executed``
            where ``mask`` is False).
        mask: `batch_shape x k` bool, a suggestion was given.
    """

    executed: Tensor
    suggested: Tensor
    mask: Tensor

    @property
    def num_suggestions(self) -> Tensor:
        """`batch_shape` long, suggestions per run."""
        return self.mask.sum(-1)

    @property
    def weights(self) -> Tensor:
        """`batch_shape x k` float64: 1 where a suggestion was given, else 0."""
        return self.mask.to(_DTYPE)

    @property
    def kinds(self) -> Tensor:
        """`batch_shape x k` long, all :attr:`ComparisonKind.COACTIVE`."""
        return torch.full(self.mask.shape, int(ComparisonKind.COACTIVE), dtype=torch.long)

    def local_comparisons(self) -> Tensor:
        """`batch_shape x k x 2` rows ``[k + i, i]``: suggested ≻ executed.

        Indices refer to ``cat([executed, suggested])`` along the item dimension.
        """
        k = self.mask.shape[-1]
        i = torch.arange(k)
        rows = torch.stack([i + k, i], dim=-1)  # k x 2
        return rows.expand(*self.mask.shape, 2)  # batch_shape x k x 2

    def index_comparisons(self) -> Tensor:
        """`batch_shape x k x 2` grid-index rows ``[suggested, executed]``.

        Raises:
            InputDataError: If the feedback is on points, not grid indices.
        """
        if self.executed.is_floating_point():
            raise InputDataError("index_comparisons needs feedback on grid indices")
        return torch.stack([self.suggested, self.executed], dim=-1)


def gradient_thresholds(gradients: Tensor, percentiles: Sequence[float] = (50.0, 75.0)) -> Tensor:
    """Per-function, per-dimension percentiles of ``|df/dx_d|`` over the grid.

    Args:
        gradients: `batch_shape x d x N` gradients.
        percentiles: Percentiles in [0, 100] (linear interpolation, as
            ``np.percentile``).

    Returns:
        `batch_shape x len(percentiles) x d` thresholds.
    """
    q = torch.tensor([p / 100.0 for p in percentiles], dtype=_DTYPE)
    out = torch.quantile(gradients.abs(), q, dim=-1)  # P x batch_shape x d
    return out.movedim(0, -2)  # batch_shape x P x d


class CoSparGradientFeedback:
    r"""CoSpar's gradient-percentile coactive rule on a grid (§2.2, exactly).

    At an executed grid point, take the gradient component :math:`g_j` with the
    largest magnitude (ties broken uniformly at random). If :math:`|g_j|` is
    below the function's 50th percentile of :math:`|\partial f/\partial x_j|`
    over the grid, give no feedback; below the 75th, move
    :math:`\lceil 0.05\, n_j\rceil` cells (2 on a 30-point axis); otherwise
    :math:`\lceil 0.10\, n_j\rceil` (3), in the direction :math:`\mathrm{sign}(g_j)`
    (taken as -1 when :math:`g_j = 0`). The move is clipped to the grid; if the
    point is unchanged, no feedback. Suggestions are not checked to improve f.

    Args:
        objective: A gridded objective with ``gradients`` and ``grid_shape``
            (one function, or a batch of functions: one per run).
        percentiles: The two percentile thresholds.
        fractions: The two move sizes as fractions of the grid cells per axis.
    """

    def __init__(
        self,
        objective: GridObjective,
        *,
        percentiles: tuple[float, float] = (50.0, 75.0),
        fractions: tuple[float, float] = (0.05, 0.10),
    ) -> None:
        if objective.gradients is None or objective.grid_shape is None:
            raise InputDataError("the objective needs gradients and grid_shape")
        self.objective = objective
        self.grid_shape = objective.grid_shape
        self.thresholds = gradient_thresholds(objective.gradients, percentiles)
        self.increments = torch.tensor(  # 2 x d
            [[math.ceil(f * n) for n in self.grid_shape] for f in fractions],
            dtype=torch.long,
        )
        strides = [math.prod(self.grid_shape[j + 1 :]) for j in range(len(self.grid_shape))]
        self.strides = torch.tensor(strides, dtype=torch.long)  # d

    def __call__(self, executed: Tensor, *, generator: GeneratorLike = None) -> CoactiveFeedback:
        r"""Suggest improvements of executed grid points.

        Args:
            executed: `batch_shape x k` long grid indices (the objective's
                batch shape first, when it is batched).
            generator: The random generator (tie-breaks).

        Returns:
            The :class:`CoactiveFeedback` in grid indices.
        """
        obj = self.objective
        if not isinstance(executed, Tensor) or executed.dtype not in (
            torch.int64,
            torch.int32,
        ):
            raise InputDataError("executed must be a long tensor of grid indices")
        if executed.dim() < 1:
            raise InputDataError("executed must be `batch_shape x k` grid indices")
        if executed.numel() and (int(executed.min()) < 0 or int(executed.max()) >= obj.num_points):
            raise InputDataError(f"executed indices must lie in [0, {obj.num_points})")
        executed = executed.long()
        batch = executed.shape[:-1]
        nb = len(obj.batch_shape)
        if nb and batch != obj.batch_shape:
            raise InputDataError(
                f"executed must be `{tuple(obj.batch_shape)} x k`, got {tuple(executed.shape)}"
            )
        d, N = len(self.grid_shape), obj.num_points
        assert obj.gradients is not None
        grads = obj.gradients.expand(*batch, d, N)  # batch x d x N
        thr = self.thresholds.expand(*batch, 2, d)  # batch x 2 x d
        idx = executed.unsqueeze(-2).expand(*batch, d, executed.shape[-1])  # batch x d x k
        g = grads.gather(-1, idx).transpose(-1, -2)  # batch x k x d
        absg = g.abs()
        r = prand(absg.shape, generator)
        top = absg == absg.amax(-1, keepdim=True)
        j = torch.where(top, r, torch.full_like(r, -1.0)).argmax(-1)  # batch x k
        gj = g.gather(-1, j.unsqueeze(-1)).squeeze(-1)  # batch x k
        lo = thr[..., 0, :].gather(-1, j)  # batch x k
        hi = thr[..., 1, :].gather(-1, j)  # batch x k
        step = torch.where(
            gj.abs() >= hi,
            self.increments[1][j],
            torch.where(gj.abs() >= lo, self.increments[0][j], torch.zeros_like(j)),
        )  # batch x k
        sign = torch.where(gj > 0, 1, -1)
        sizes = torch.tensor(self.grid_shape, dtype=torch.long)
        coord = (executed // self.strides[j]) % sizes[j]  # batch x k
        new = (coord + sign * step).clamp(torch.zeros_like(coord), sizes[j] - 1)
        mask = new != coord
        suggested = executed + (new - coord) * self.strides[j]
        return CoactiveFeedback(executed, suggested, mask)


def _finite_gradient(
    utility: Callable[[Tensor], Tensor],
    X: Tensor,
    f0: Tensor,
    eps: float,
    upper: Tensor | None = None,
) -> Tensor:
    """Forward differences (as ``scipy.optimize.approx_fprime``), `... x d`.

    Where ``x_j + eps`` would leave the box (``upper``), the difference is taken
    backwards, so that points on the box's edge need no utility outside it.
    """
    h = torch.full_like(X, eps)
    if upper is not None:
        h = torch.where(X + eps > upper, -h, h)
    Xp = X.unsqueeze(-2) + torch.diag_embed(h)  # ... x d x d
    return (utility(Xp) - f0.unsqueeze(-1)) / h  # ... x d


class GradientFeedback:
    r"""LineCoSpar's gradient rule for smooth objectives such as Hartmann (§3.2).

    With :math:`g = \nabla u(x)` (autograd, or forward differences with step
    ``eps`` as ``scipy.optimize.approx_fprime``), take
    :math:`j = \arg\max_j |g_j|`; if :math:`|g_j| >` ``threshold`` (in the
    utility's raw units), propose
    :math:`x' = x + \text{step}\,\mathrm{sign}(g_j)\, e_j` and keep it only if
    :math:`u(x') > u(x)`. A proposal outside the box is clipped to it
    (``out_of_bounds="clip"``, a shorter move) or dropped (``"drop"``); the
    reference script does neither and lets suggestions leave the box.

    The rule is applied to whatever points it is given; the loop gives it every
    executed action (the thesis: "for each sampled action"), whereas the
    reference script applies it to the preferred action of each answered pair.

    Args:
        utility: The hidden utility, `batch_shape x d` -> `batch_shape`.
        bounds: `2 x d` box.
        step: The move along the chosen coordinate.
        threshold: The smallest :math:`|g_j|` that yields feedback.
        method: ``"autograd"`` or ``"finite-difference"``.
        eps: The finite-difference step.
        out_of_bounds: ``"clip"`` or ``"drop"`` proposals outside the box.
    """

    def __init__(
        self,
        utility: Callable[[Tensor], Tensor],
        bounds: Tensor,
        *,
        step: float = 0.1,
        threshold: float = 1.0,
        method: str = "autograd",
        eps: float = math.sqrt(torch.finfo(torch.float64).eps),
        out_of_bounds: str = "clip",
    ) -> None:
        if method not in ("autograd", "finite-difference"):
            raise InputDataError(
                f"method must be 'autograd' or 'finite-difference', got {method!r}"
            )
        if out_of_bounds not in ("clip", "drop"):
            raise InputDataError(f"out_of_bounds must be 'clip' or 'drop', got {out_of_bounds!r}")
        self.utility = utility
        self.bounds = torch.as_tensor(bounds, dtype=_DTYPE)
        self.step, self.threshold, self.method, self.eps = step, threshold, method, eps
        self.out_of_bounds = out_of_bounds

    def gradient(self, X: Tensor) -> Tensor:
        """`batch_shape x d` gradient of the utility at `batch_shape x d` points."""
        if self.method == "finite-difference":
            with torch.no_grad():
                return _finite_gradient(self.utility, X, self.utility(X), self.eps, self.bounds[1])
        with torch.enable_grad():
            Xr = X.detach().clone().requires_grad_(True)
            (grad,) = torch.autograd.grad(self.utility(Xr).sum(), Xr)
        return grad

    def __call__(self, X: Tensor, *, generator: GeneratorLike = None) -> CoactiveFeedback:
        r"""Suggest improvements of executed points.

        Args:
            X: `batch_shape x k x d` executed points.
            generator: Unused (the rule is deterministic); accepted for a
                uniform interface.

        Returns:
            The :class:`CoactiveFeedback` on points.
        """
        X = check_points(X, self.bounds.shape[-1])
        g = self.gradient(X)  # batch x k x d
        j = g.abs().argmax(-1, keepdim=True)  # batch x k x 1
        gj = g.gather(-1, j)  # batch x k x 1
        move = torch.zeros_like(X).scatter(-1, j, self.step * torch.sign(gj))
        Xn = torch.minimum(torch.maximum(X + move, self.bounds[0]), self.bounds[1])
        inside = (Xn == X + move).all(-1)  # batch x k, no clipping needed
        with torch.no_grad():
            better = self.utility(Xn) > self.utility(X)  # batch x k
        mask = (gj.squeeze(-1).abs() > self.threshold) & better & (Xn != X).any(-1)
        if self.out_of_bounds == "drop":
            mask = mask & inside
        return CoactiveFeedback(X, torch.where(mask.unsqueeze(-1), Xn, X), mask)


class BoxFeedback:
    r"""POLAR's box rule with linear distances (§3.2; not POLAR's squared-distance bug).

    If the normalized utility of the executed action is below 0.3, suggest the
    best action :math:`x'` with :math:`|x'_j - x_j| \le 0.2\,(u_j - l_j)` for
    every :math:`j`; if below 0.6, the same with 0.1; give it only if
    :math:`u(x') > u(x)`. The best action in the box is taken over a given
    candidate set, or over ``num_samples`` uniform draws in the box (clipped
    to the bounds).

    Args:
        utility: The hidden utility, `batch_shape x d` -> `batch_shape`.
        bounds: `2 x d` box.
        normalizer: Maps utilities to normalized ones (default:
            ``utility.normalize``, e.g. of an
            :class:`~prefopt.simulation.objectives.Objective`).
        candidates: Optional `N x d` (or `batch_shape x N x d`) candidate set.
        num_samples: Random candidates per action when ``candidates`` is None.
        levels: ``((threshold, half_width), ...)`` in increasing threshold order.
    """

    def __init__(
        self,
        utility: Callable[[Tensor], Tensor],
        bounds: Tensor,
        *,
        normalizer: Callable[[Tensor], Tensor] | None = None,
        candidates: Tensor | None = None,
        num_samples: int = 256,
        levels: Sequence[tuple[float, float]] = ((0.3, 0.2), (0.6, 0.1)),
    ) -> None:
        normalizer = normalizer or getattr(utility, "normalize", None)
        if normalizer is None:
            raise InputDataError("BoxFeedback needs a normalizer (or an Objective utility)")
        self.utility, self.normalizer = utility, normalizer
        self.bounds = torch.as_tensor(bounds, dtype=_DTYPE)
        if candidates is not None:
            candidates = check_points(candidates, self.bounds.shape[-1], "candidates")
        self.candidates = candidates
        if num_samples < 1:
            raise InputDataError(f"num_samples must be >= 1, got {num_samples}")
        self.num_samples = num_samples
        self.levels = sorted(levels)

    def half_width(self, normalized: Tensor) -> Tensor:
        """Box half-width fraction per action (0 where no feedback is due)."""
        out = torch.zeros_like(normalized)
        for threshold, width in reversed(self.levels):
            out = torch.where(normalized < threshold, torch.full_like(out, width), out)
        return out

    def __call__(self, X: Tensor, *, generator: GeneratorLike = None) -> CoactiveFeedback:
        r"""Suggest improvements of executed points.

        Args:
            X: `batch_shape x k x d` executed points.
            generator: The random generator (random candidates).

        Returns:
            The :class:`CoactiveFeedback` on points.
        """
        X = check_points(X, self.bounds.shape[-1])
        if X.dim() < 2:
            raise InputDataError(f"X must be `batch_shape x k x d`, got {tuple(X.shape)}")
        lb, ub = self.bounds[0], self.bounds[1]
        with torch.no_grad():
            v = self.utility(X)  # batch x k
            h = self.half_width(self.normalizer(v))  # batch x k
            hw = h.unsqueeze(-1) * (ub - lb)  # batch x k x d
            if self.candidates is None:
                lo = torch.maximum(X - hw, lb).unsqueeze(-2)  # batch x k x 1 x d
                hi = torch.minimum(X + hw, ub).unsqueeze(-2)
                shape = (*X.shape[:-1], self.num_samples, X.shape[-1])
                C = lo + (hi - lo) * prand(shape, generator)
                cv = self.utility(C)  # batch x k x S
                best_v, best_i = cv.max(-1)  # batch x k
                best = C.gather(-2, best_i[..., None, None].expand(*X.shape[:-1], 1, X.shape[-1]))
                best = best.squeeze(-2)  # batch x k x d
            else:
                C = self.candidates
                batch = X.shape[:-2]
                Cb = C.expand(*batch, *C.shape[-2:])  # batch x N x d
                cv = self.utility(Cb)  # batch x N
                # (a relative tolerance: a grid point on the box's edge, e.g. 0.35 - 0.25
                # = 0.10000000000000003 for half-width 0.1, belongs to the box)
                tol = hw.unsqueeze(-2) * (1.0 + 1e-9)
                inside = ((Cb.unsqueeze(-3) - X.unsqueeze(-2)).abs() <= tol).all(-1)
                masked = torch.where(inside, cv.unsqueeze(-2), -math.inf)  # batch x k x N
                best_v, best_i = masked.max(-1)  # batch x k
                best = Cb.gather(-2, best_i.unsqueeze(-1).expand(*best_i.shape, X.shape[-1]))
        mask = (h > 0) & (best_v > v)
        return CoactiveFeedback(X, torch.where(mask.unsqueeze(-1), best, X), mask)


class RandomStepFeedback:
    r"""The LineCoSpar random-polynomial rule (``docs/algorithms.md`` §3.2).

    Up to ``num_tries`` times, pick a random dimension :math:`j` and direction
    :math:`\pm 1` and propose :math:`x' = x \pm \delta_j e_j`; give the first
    in-bounds proposal with :math:`u(x') - u(x) > \text{threshold}`. All tries
    are drawn at once (batched), so the rule is reproducible from the generator.
    """

    def __init__(
        self,
        utility: Callable[[Tensor], Tensor],
        bounds: Tensor,
        step: Tensor,
        *,
        threshold: float = 0.1,
        num_tries: int = 50,
    ) -> None:
        r"""Create the rule.

        Args:
            utility: Batched utility, `batch x q x d -> batch x q`.
            bounds: `2 x d` box.
            step: `d` steps :math:`\delta`.
            threshold: Required improvement of the utility.
            num_tries: Random proposals per executed action.
        """
        self.utility, self.bounds = utility, torch.as_tensor(bounds, dtype=_DTYPE)
        if self.bounds.dim() != 2 or self.bounds.shape[0] != 2:
            raise InputDataError(f"bounds must be `2 x d`, got {tuple(self.bounds.shape)}")
        self.step = check_step(step, self.bounds.shape[-1])
        self.threshold, self.num_tries = threshold, check_count(num_tries, "num_tries")

    def __call__(self, X: Tensor, *, generator: GeneratorLike = None) -> CoactiveFeedback:
        """Suggest for `batch x k x d` executed actions."""
        if not isinstance(X, Tensor) or X.dim() < 2:
            raise InputDataError("X must be a finite `batch x k x d` tensor")
        X = check_points(X, self.bounds.shape[-1])
        *batch, k, d = X.shape
        T = self.num_tries
        dims = prandint(0, d, (*batch, k, T), generator)
        signs = prandint(0, 2, (*batch, k, T), generator) * 2 - 1
        move = torch.nn.functional.one_hot(dims, d).to(_DTYPE) * (
            signs.to(_DTYPE) * self.step[dims]
        ).unsqueeze(-1)
        prop = X.unsqueeze(-2) + move  # batch x k x T x d
        inside = ((prop >= self.bounds[0]) & (prop <= self.bounds[1])).all(-1)
        # out-of-box tries are no candidates: evaluated at a clamped copy (a utility
        # need not be defined outside its box) and masked out
        safe = torch.minimum(torch.maximum(prop, self.bounds[0]), self.bounds[1])
        u_x = self.utility(X)  # batch x k
        u_p = self.utility(safe.reshape(*batch, k * T, d)).reshape(*batch, k, T)
        good = inside & (u_p - u_x.unsqueeze(-1) > self.threshold)  # batch x k x T
        first = good.to(torch.int8).argmax(-1)  # batch x k
        mask = good.any(-1)
        chosen = prop.gather(-2, first.unsqueeze(-1).unsqueeze(-1).expand(*batch, k, 1, d)).squeeze(
            -2
        )
        suggested = torch.where(mask.unsqueeze(-1), chosen, X)
        return CoactiveFeedback(X, suggested, mask)
