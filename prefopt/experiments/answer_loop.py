r"""The batched loop of the answer studies: CoSpar and LineCoSpar with every answer type.

Runs advance in lockstep; every run has the same rows (a pair per trial, and a
label per trial where labels are used; identical actions get weight 0), so one
batched Laplace solve (:mod:`prefopt.models.laplace`) serves every run.
Posterior draws are pathwise: a prior draw :math:`f_0` on the candidates plus
:math:`K(C, X) \tilde A^\top (\hat\beta - S B^{-1}(S \tilde A f_0(X) + \epsilon))`,
whose covariance is exactly the Laplace posterior's.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor

from prefopt.data import AnswerType, equal_points
from prefopt.models import laplace
from prefopt.models.intervals import RowLink
from prefopt.models.ordinal import AnswerLikelihood
from prefopt.models.presets import COSPAR_2D, LINECOSPAR, GPPreset
from prefopt.random import rand as prand
from prefopt.random import randn as prandn
from prefopt.simulation import SimulatedUser, hartmann, load_cospar_2d_objectives

__all__ = ["BAND_GRID", "LABEL_NOISE", "LABEL_THRESHOLDS", "REFIT_EVERY", "run_method"]

BAND_GRID = (0.25, 0.5, 1.0, 2.0, 4.0, 8.0)
"""Candidate model bands, in units of the pair scale :math:`s` of the preset."""
REFIT_EVERY = 10
LABEL_THRESHOLDS = (0.2, 0.4, 0.6, 0.8)
LABEL_NOISE = 0.05


@dataclass
class _Problem:
    """One problem of a study: how to draw, evaluate and normalize actions."""

    name: str
    preset: GPPreset
    dim: int
    values: Callable[[Tensor], Tensor]  # R x q x d -> R x q
    normalize: Callable[[Tensor], Tensor]  # R x q -> R x q
    grid: Tensor | None = None  # N x d candidates (CoSpar)


def _problems(runs: int) -> dict[str, _Problem]:
    grid_obj = load_cospar_2d_objectives()[torch.arange(runs)]

    def grid_values(X: Tensor) -> Tensor:
        return grid_obj.values_at(grid_obj.index_of(X))

    H = hartmann(6)
    return {
        "cospar-2d": _Problem(
            "cospar-2d", COSPAR_2D, 2, grid_values, grid_obj.normalize, grid_obj.points
        ),
        "linecospar-h6": _Problem("linecospar-h6", LINECOSPAR, 6, H, H.normalize),
    }


def _likelihood(preset: GPPreset, labels: bool) -> AnswerLikelihood:
    """The preset's link; a labelling scale at the latent prior's quantiles if ``labels``."""
    kw: dict = {}
    if labels:
        sd = preset.outputscale**0.5
        q = torch.tensor([0.2, 0.4, 0.6, 0.8], dtype=torch.float64)
        kw = dict(thresholds=(sd * torch.special.ndtri(q)).tolist(), label_noise=sd / 4)
    return AnswerLikelihood(preset.link, preset.noise, **kw).fix()


class _Runs:
    """The actions and rows of every run (padded to the same count), and the dual mode."""

    def __init__(self, runs: int, dim: int) -> None:
        f64 = torch.float64
        self.X = torch.zeros(runs, 0, dim, dtype=f64)
        self.grid_index = torch.zeros(runs, 0, dtype=torch.long)
        self.comps = torch.zeros(runs, 0, 2, dtype=torch.long)
        self.answers = torch.zeros(runs, 0, dtype=torch.long)
        self.levels = torch.zeros(runs, 0, dtype=torch.long)
        self.weights = torch.zeros(runs, 0, dtype=f64)
        self.beta = torch.zeros(runs, 0, dtype=f64)

    def add(self, comps: Tensor, answers: Tensor, levels: Tensor, weights: Tensor) -> None:
        self.comps = torch.cat([self.comps, comps.unsqueeze(1)], 1)
        self.answers = torch.cat([self.answers, answers.unsqueeze(1)], 1)
        self.levels = torch.cat([self.levels, levels.unsqueeze(1)], 1)
        self.weights = torch.cat([self.weights, weights.unsqueeze(1)], 1)
        self.beta = torch.cat([self.beta, torch.zeros_like(weights).unsqueeze(1)], 1)


def _mode(
    runs: _Runs, lik: AnswerLikelihood, K: Tensor, band: Tensor | None
) -> tuple[laplace.LaplaceState, laplace.RowObservations, RowLink]:
    kinds = torch.zeros_like(runs.answers)
    obs = laplace.RowObservations(
        runs.comps, lik.row_scale(kinds, runs.answers), runs.answers != AnswerType.LABEL
    )
    link = lik.bind(runs.answers, runs.levels, kinds, band=band)
    M = obs.gram(K)
    state = laplace.find_mode(M, link, runs.weights, init=runs.beta)
    return state, obs, link


def _select_band(runs: _Runs, lik: AnswerLikelihood, K: Tensor, scale: float) -> Tensor:
    """Per run, the band of :data:`BAND_GRID` with the largest Laplace evidence (`R`)."""
    J, R = len(BAND_GRID), K.shape[0]
    grid = torch.tensor(BAND_GRID, dtype=torch.float64) * scale
    rep = _Runs(J * R, 1)
    rep.comps = runs.comps.repeat(J, 1, 1)
    rep.answers, rep.levels = runs.answers.repeat(J, 1), runs.levels.repeat(J, 1)
    rep.weights, rep.beta = runs.weights.repeat(J, 1), runs.beta.repeat(J, 1)
    band = grid.repeat_interleave(R)
    state, _, link = _mode(rep, lik, K.repeat(J, 1, 1), band)
    assert state.gram is not None
    evidence = laplace.log_evidence(state.gram, state, link, rep.weights)  # J R
    return grid[evidence.reshape(J, R).argmax(0)]


def _draw(
    state: laplace.LaplaceState,
    obs: laplace.RowObservations,
    K_cx: Tensor | None,
    f0_c: Tensor,
    f0_x: Tensor,
    generator: torch.Generator,
    grid_index: Tensor | None = None,
    prior: tuple[Tensor, Tensor] | None = None,
) -> Tensor:
    r"""One Laplace posterior draw on the candidates (`R x N`), pathwise.

    ``K_cx`` is `R x N x n`; or ``None`` on a grid, whose shared `N x N` covariance
    (``prior[0]``) multiplies the dual vector scattered onto the grid points
    ``grid_index`` (`R x n`).
    """
    s = state.sqrt_lam
    eps = prandn(s.shape, generator)
    rhs = s * obs.apply(f0_x) + eps
    u = state.beta - s * laplace.chol_solve(rhs.unsqueeze(-1), state.chol).squeeze(-1)
    v = obs.adjoint(u, f0_x.shape[-1])  # R x n
    if K_cx is None:
        assert grid_index is not None and prior is not None
        on_grid = v.new_zeros(f0_c.shape).scatter_add_(-1, grid_index, v)
        return f0_c + on_grid @ prior[0]
    return f0_c + (K_cx @ v.unsqueeze(-1)).squeeze(-1)


def _line(center: Tensor, generator: torch.Generator, points: int = 21) -> Tensor:
    """`R x points x d` lattice actions (step 0.1) on a random line through ``center``."""
    R, d = center.shape
    v = prandn((R, d), generator)
    v = v / v.norm(dim=-1, keepdim=True)
    with torch.no_grad():
        inv = 1.0 / torch.where(v.abs() < 1e-12, 1e-12, v)
        lo = torch.maximum(-center * inv, (1 - center) * inv)  # per-dim exits
        hi = torch.minimum(-center * inv, (1 - center) * inv)
        t_max, t_min = lo.min(-1).values, hi.max(-1).values  # (R,)
    t = torch.linspace(0, 1, points, dtype=torch.float64)
    t = t_min.unsqueeze(-1) + (t_max - t_min).unsqueeze(-1) * t  # R x points
    P = center.unsqueeze(1) + t.unsqueeze(-1) * v.unsqueeze(1)
    return (P.clamp(0, 1) * 10).round() / 10


def _first_actions(problem: _Problem, runs: int, gen: torch.Generator) -> Tensor:
    if problem.grid is not None:
        return problem.grid[(prand((runs,), gen) * len(problem.grid)).long()]
    return (prand((runs, problem.dim), gen) * 10).round() / 10


def _next_actions(
    problem: _Problem,
    data: _Runs,
    state: laplace.LaplaceState,
    obs: laplace.RowObservations,
    K: Tensor,
    prior: tuple[Tensor, Tensor] | None,
    gen: torch.Generator,
) -> Tensor:
    """The maximizer of one posterior draw over the candidates, `R x d`."""
    R, n, d = data.X.shape
    kernel, nugget = problem.preset.covar_module(d), problem.preset.nugget
    if prior is not None:  # the grid: its prior factor is shared by every run
        Kg, Lg = prior
        C = problem.grid.expand(R, -1, -1)  # type: ignore[union-attr]
        f0_c = prandn((R, Kg.shape[0]), gen) @ Lg.T
        f0_x = f0_c.gather(-1, data.grid_index)
        K_cx = None  # K(C, X) v as K_grid (v scattered onto the grid)
    else:  # the visited actions and a random line through the best of them
        mean_x = (K @ obs.adjoint(state.beta, n).unsqueeze(-1)).squeeze(-1)
        best = data.X[torch.arange(R), mean_x.argmax(-1)]
        C = torch.cat([data.X, _line(best, gen)], 1)
        K_cc = kernel(C).to_dense() + nugget * equal_points(C, C).to(torch.float64)
        eye = torch.eye(C.shape[1], dtype=torch.float64)
        L_cc = torch.linalg.cholesky(K_cc + 1e-9 * problem.preset.outputscale * eye)
        f0_c = (L_cc @ prandn((R, C.shape[1], 1), gen)).squeeze(-1)
        f0_x, K_cx = f0_c[:, :n], K_cc[:, :, :n]
    f = _draw(state, obs, K_cx, f0_c, f0_x, gen, data.grid_index, prior)
    return C[torch.arange(R), f.argmax(-1)]


def run_method(
    problem: _Problem,
    user: SimulatedUser,
    *,
    runs: int,
    trials: int,
    model_ties: bool,
    use_labels: bool,
    seed: int,
) -> tuple[Tensor, Tensor]:
    """One method on one problem: `R x T` values and normalized values of the actions."""
    gen = torch.Generator().manual_seed(seed)
    preset = problem.preset
    lik = _likelihood(preset, use_labels)
    kernel = preset.covar_module(problem.dim)
    scale = float(lik.scale(torch.zeros(1, dtype=torch.long)))
    band = torch.full((runs,), BAND_GRID[2] * scale, dtype=torch.float64) if model_ties else None
    data = _Runs(runs, problem.dim)
    values = torch.zeros(runs, trials, dtype=torch.float64)
    normalized = torch.zeros_like(values)
    f64 = torch.float64
    with torch.no_grad():
        prior = None
        if problem.grid is not None:
            N = len(problem.grid)
            Kg = kernel(problem.grid).to_dense() + preset.nugget * torch.eye(N, dtype=f64)
            prior = (Kg, torch.linalg.cholesky(Kg))
        for t in range(trials):
            n = data.X.shape[1]
            if t == 0:
                x = _first_actions(problem, runs, gen)
            else:
                if prior is not None:
                    idx = data.grid_index
                    K = prior[0][idx.unsqueeze(-1), idx.unsqueeze(-2)]
                else:
                    K = kernel(data.X).to_dense() + preset.nugget * equal_points(data.X, data.X).to(
                        f64
                    )
                if band is not None and t % REFIT_EVERY == 0:
                    band = _select_band(data, lik, K, scale)
                state, obs, _ = _mode(data, lik, K, band)
                data.beta = state.beta
                x = _next_actions(problem, data, state, obs, K, prior, gen)
            v = problem.values(x.unsqueeze(1))  # R x 1
            values[:, t], normalized[:, t] = v[:, 0], problem.normalize(v)[:, 0]
            data.X = torch.cat([data.X, x.unsqueeze(1)], 1)
            if problem.grid is not None:
                data.grid_index = torch.cat(
                    [data.grid_index, _grid_index(problem.grid, x).unsqueeze(-1)], -1
                )
            if t > 0:  # the new action (index n) against the previous one (n - 1)
                comps, answers = user.answer_values(
                    normalized[:, [t, t - 1]], torch.tensor([[0, 1]]), generator=gen
                )
                comps = torch.where(comps[:, 0] == 0, n, n - 1)
                same = (data.X[:, n] == data.X[:, n - 1]).all(-1)
                data.add(comps, answers[:, 0], torch.zeros_like(answers[:, 0]), (~same).to(f64))
            if use_labels:
                levels = user.label_values(normalized[:, t : t + 1], generator=gen)[:, 0]
                data.add(
                    torch.full((runs, 2), n, dtype=torch.long),
                    torch.full_like(levels, int(AnswerType.LABEL)),
                    levels,
                    torch.ones(runs, dtype=f64),
                )
    return values, normalized


def _grid_index(grid: Tensor, x: Tensor) -> Tensor:
    """Row of each of `R x d` points ``x`` in the `N x d` grid (`R`)."""
    return (x.unsqueeze(1) - grid.unsqueeze(0)).abs().sum(-1).argmin(-1)
