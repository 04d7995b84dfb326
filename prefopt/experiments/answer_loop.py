r"""The batched loop of the answer studies: CoSpar and LineCoSpar with every answer type.

Runs advance in lockstep (``n = 1, b = 1``): every trial builds one
:class:`~prefopt.models.AnswerGP` batched over the runs (strict, tie and label
rows; a pair of identical actions gets weight 0) and asks prefopt's own
strategy for the next action:

- on the CoSpar grid, :class:`~prefopt.acquisition.strategies.CoSparStrategy`
  (one joint posterior draw on the grid, reusing the grid's prior factor);
- in the Hartmann box, :class:`~prefopt.acquisition.strategies.LineCoSparStrategy`
  (the posterior-mean incumbent over each run's registry of distinct visited
  actions, a random line through it with the box's step, a draw on
  ``visited ∪ line``), as the preference loop runs it, without coactive feedback.

Every random number of run ``r`` comes from that run's own generator (seeded
from the study seed and ``r``), so run ``r`` of a batch equals run ``r`` alone
(up to exact ties of the posterior mean, e.g. two actions with the same label and
no comparison between them, which rounding breaks, possibly differently).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from prefopt.acquisition.protocol import QueryContext, Strategy
from prefopt.acquisition.strategies import CoSparStrategy, LineCoSparStrategy
from prefopt.data import AnswerType
from prefopt.exceptions import InputDataError
from prefopt.models.answer_gp import AnswerGP
from prefopt.models.candidates import CandidateCache, CandidatePrior
from prefopt.models.intervals import RowLink
from prefopt.models.ordinal import AnswerLikelihood
from prefopt.models.presets import COSPAR_2D, LINECOSPAR, GPPreset
from prefopt.random import RunGenerators
from prefopt.simulation import SimulatedUser, hartmann, load_cospar_2d_objectives

__all__ = [
    "BAND_GRID",
    "LABEL_NOISE",
    "LABEL_THRESHOLDS",
    "MAX_RUNS",
    "REFIT_EVERY",
    "StudyProblem",
    "run_method",
    "study_problems",
]

BAND_GRID = (0.25, 0.5, 1.0, 2.0, 4.0, 8.0)
"""Candidate model bands, in units of the pair scale :math:`s` of the preset."""
REFIT_EVERY = 10
LABEL_THRESHOLDS = (0.2, 0.4, 0.6, 0.8)
LABEL_NOISE = 0.05
MAX_RUNS = 100
"""Runs of a study (one CoSpar 2-D function each)."""

f64 = torch.float64


@dataclass
class StudyProblem:
    """One problem of a study: its domain and how to evaluate and normalize actions."""

    name: str
    preset: GPPreset
    dim: int
    values: Callable[[Tensor], Tensor]  # R x q x d -> R x q
    normalize: Callable[[Tensor], Tensor]  # R x q -> R x q
    grid: Tensor | None = None  # N x d candidates (CoSpar)
    bounds: Tensor | None = None  # 2 x d box (LineCoSpar)
    step: Tensor | None = None  # d line step (LineCoSpar)


def _check_run_ids(run_ids: Sequence[int]) -> Tensor:
    ids = torch.as_tensor(list(run_ids), dtype=torch.long)
    if ids.numel() == 0 or bool(((ids < 0) | (ids >= MAX_RUNS)).any()):
        raise InputDataError(f"run ids must be a non-empty list in [0, {MAX_RUNS}), got {run_ids}")
    return ids


def study_problems(runs: int | Sequence[int]) -> dict[str, StudyProblem]:
    """The problems of ``runs`` runs, or of the runs with these ids (run ``r``: function ``r``)."""
    ids = _check_run_ids(range(runs) if isinstance(runs, int) else runs)
    grid_obj = load_cospar_2d_objectives()[ids]

    def grid_values(X: Tensor) -> Tensor:
        return grid_obj.values_at(grid_obj.index_of(X))

    H = hartmann(6)
    step = torch.full((6,), 0.1, dtype=f64)
    return {
        "cospar-2d": StudyProblem(
            "cospar-2d", COSPAR_2D, 2, grid_values, grid_obj.normalize, grid=grid_obj.points
        ),
        "linecospar-h6": StudyProblem(
            "linecospar-h6", LINECOSPAR, 6, H, H.normalize, bounds=H.bounds, step=step
        ),
    }


def _run_generators(seed: int, run_ids: Tensor) -> RunGenerators:
    """Run ``r``'s generator depends on ``seed`` and ``r`` only."""
    seeds = torch.randint(0, 2**62, (MAX_RUNS,), generator=torch.Generator().manual_seed(seed))
    return RunGenerators.from_seeds(seeds[run_ids].tolist())


class _RunBands(AnswerLikelihood):
    """The study's likelihood, with one indifference band per batch member (or none)."""

    run_band: Tensor | None = None

    def bind(
        self, answers: Tensor, levels: Tensor, kinds: Tensor, band: Tensor | None = None
    ) -> RowLink:
        """As :meth:`AnswerLikelihood.bind`, with :attr:`run_band` as the default bands."""
        return super().bind(answers, levels, kinds, band=self.run_band if band is None else band)


def _likelihood(preset: GPPreset, labels: bool, band: Tensor | None) -> _RunBands:
    """The preset's link; a labelling scale at the latent prior's quantiles if ``labels``."""
    kw: dict = {}
    if labels:
        sd = preset.outputscale**0.5
        q = torch.tensor(LABEL_THRESHOLDS, dtype=f64)
        kw = dict(thresholds=(sd * torch.special.ndtri(q)).tolist(), label_noise=sd / 4)
    lik = _RunBands(preset.link, preset.noise, **kw).fix()
    if band is not None:
        lik.run_band = band
    return lik


class _Rows:
    """Every run's answer rows (the same count in every run) and visited actions."""

    def __init__(self, runs: int, dim: int, grid: Tensor | None) -> None:
        self.comps = torch.zeros(runs, 0, 2, dtype=torch.long)
        self.answers = torch.zeros(runs, 0, dtype=torch.long)
        self.levels = torch.zeros(runs, 0, dtype=torch.long)
        self.weights = torch.zeros(runs, 0, dtype=f64)
        self.beta: Tensor | None = None  # the last mode (warm start)
        if grid is None:  # box: a registry of distinct actions, slot 0 an unused placeholder
            self.points = torch.full((runs, 1, dim), 0.5, dtype=f64)
        else:
            self.points = grid.expand(runs, *grid.shape)
        self.valid = torch.zeros(runs, self.points.shape[1], dtype=torch.bool)
        self.count = torch.ones(runs, dtype=torch.long)

    def add(self, comps: Tensor, answers: Tensor, levels: Tensor, weights: Tensor) -> None:
        """Append one row per run (`R x 2`, `R`, `R`, `R`)."""
        self.comps = torch.cat([self.comps, comps.unsqueeze(1)], 1)
        self.answers = torch.cat([self.answers, answers.unsqueeze(1)], 1)
        self.levels = torch.cat([self.levels, levels.unsqueeze(1)], 1)
        self.weights = torch.cat([self.weights, weights.unsqueeze(1)], 1)

    def register(self, x: Tensor) -> Tensor:
        """Registry index of each run's action ``x`` (`R x d`), appending new ones (`R`)."""
        R = x.shape[0]
        eq = (self.points == x.unsqueeze(1)).all(-1) & self.valid  # R x V
        found = eq.any(-1)
        if not bool(found.all()):
            if int(self.count.max()) >= self.points.shape[1]:
                self.points = torch.cat([self.points, self.points[:, :1]], 1)
                self.valid = torch.cat([self.valid, self.valid.new_zeros(R, 1)], 1)
            rows = torch.arange(R)[~found]
            self.points[rows, self.count[~found]] = x[~found]
            self.valid[rows, self.count[~found]] = True
        idx = torch.where(found, eq.to(torch.int8).argmax(-1), self.count)
        self.count = self.count + (~found).long()
        return idx

    def model(
        self, lik: AnswerLikelihood, problem: StudyProblem, cache: CandidateCache, reps: int = 1
    ) -> AnswerGP:
        """The batched model of every run's rows (``reps`` stacked copies: `reps * R`)."""
        kernel = problem.preset.covar_module(problem.dim)
        warm = None
        if self.beta is not None and reps == 1:
            extra = self.comps.shape[1] - self.beta.shape[-1]
            warm = torch.cat([self.beta, self.beta.new_zeros(self.beta.shape[0], extra)], -1)
        if cache.prior is not None:
            cache = CandidateCache(prior=cache.prior, index=cache.index.repeat(reps, 1))  # type: ignore[union-attr]
        m = self.comps.shape[1]
        return AnswerGP(
            self.points.repeat(reps, 1, 1),
            self.comps.repeat(reps, 1, 1),
            answers=self.answers.repeat(reps, 1),
            levels=self.levels.repeat(reps, 1),
            weights=self.weights.repeat(reps, 1) if m else None,
            likelihood=lik,
            covar_module=kernel,
            nugget=problem.preset.nugget,
            warm_start=warm,
            newton_tol=1e-10,  # runs agree with the same runs alone to ~1e-12
            candidates=cache,
        ).eval()


def _select_band(
    rows: _Rows, lik: _RunBands, problem: StudyProblem, cache: CandidateCache
) -> Tensor:
    """Per run, the band of :data:`BAND_GRID` with the largest Laplace evidence (`R`)."""
    J, R = len(BAND_GRID), rows.comps.shape[0]
    scale = float(lik.scale(torch.zeros(1, dtype=torch.long)))
    grid = torch.tensor(BAND_GRID, dtype=f64) * scale
    previous, lik.run_band = lik.run_band, grid.repeat_interleave(R)
    try:
        evidence = rows.model(lik, problem, cache, reps=J).log_marginal_likelihood()  # J R
    finally:
        lik.run_band = previous
    return grid[evidence.reshape(J, R).argmax(0)]


def _context(
    problem: StudyProblem,
    model: AnswerGP,
    rows: _Rows,
    last: Tensor | None,
    gens: RunGenerators,
    cache: CandidateCache,
) -> QueryContext:
    R = rows.comps.shape[0]
    buffer = rows.points.new_zeros(R, 0, problem.dim)
    if last is not None:
        buffer = rows.points[torch.arange(R), last].unsqueeze(1)
    if problem.grid is not None:
        return QueryContext(model, problem.grid, None, None, None, False, buffer, gens, cache)
    return QueryContext(
        model, rows.points, rows.valid, problem.bounds, problem.step, False, buffer, gens
    )


def run_method(
    problem: StudyProblem,
    user: SimulatedUser,
    *,
    runs: int | Sequence[int],
    trials: int,
    model_ties: bool,
    use_labels: bool,
    seed: int,
) -> tuple[Tensor, Tensor]:
    """One method on one problem: `R x T` values and normalized values of the actions.

    Args:
        problem: From :func:`study_problems` for the same ``runs``.
        user: The simulated person (answers, ties and labels).
        runs: The number of runs, or the ids of the runs (each reproducible alone).
        trials: Actions per run (one comparison with the previous action from the second).
        model_ties: Fit the band by evidence (else ties get weight 0).
        use_labels: Add the person's label of every executed action.
        seed: Study seed.

    Returns:
        `R x T` values and normalized values of the executed actions.
    """
    ids = _check_run_ids(range(runs) if isinstance(runs, int) else runs)
    R = ids.numel()
    gens = _run_generators(seed, ids)
    preset = problem.preset
    band = None
    lik = _likelihood(preset, use_labels, band)
    scale = float(lik.scale(torch.zeros(1, dtype=torch.long)))
    if model_ties:
        lik.run_band = torch.full((R,), BAND_GRID[2] * scale, dtype=f64)
    rows = _Rows(R, problem.dim, problem.grid)
    strategy: Strategy = LineCoSparStrategy(1, 1) if problem.grid is None else CoSparStrategy(1, 1)
    cache = CandidateCache()
    if problem.grid is not None:
        probe = AnswerGP(
            problem.grid,
            torch.zeros(0, 2, dtype=torch.long),
            covar_module=preset.covar_module(problem.dim),
            nugget=preset.nugget,
        )
        cache = CandidateCache(
            prior=CandidatePrior.compute(probe, problem.grid),
            index=torch.arange(len(problem.grid)).expand(R, -1),
        )
    values = torch.zeros(R, trials, dtype=f64)
    normalized = torch.zeros_like(values)
    last: Tensor | None = None
    with torch.no_grad():
        for t in range(trials):
            if model_ties and t > 0 and t % REFIT_EVERY == 0:
                lik.run_band = _select_band(rows, lik, problem, cache)
            model = rows.model(lik, problem, cache)
            query = strategy.propose(_context(problem, model, rows, last, gens, cache))
            if rows.comps.shape[1]:
                rows.beta = model.laplace_state().beta
            if problem.grid is not None:
                assert query.candidate_indices is not None
                idx = query.candidate_indices[:, 0]
            else:
                idx = rows.register(query.points[:, 0])
            x = rows.points[torch.arange(R), idx]
            v = problem.values(x.unsqueeze(1))  # R x 1
            values[:, t], normalized[:, t] = v[:, 0], problem.normalize(v)[:, 0]
            if last is not None:  # the new action against the previous one
                comps, answers = user.answer_values(
                    normalized[:, [t, t - 1]], torch.tensor([[0, 1]]), generator=gens
                )  # R x 1 x 2 rows into [new, previous], R x 1 answer types
                pair = torch.where(comps[:, 0] == 0, idx.unsqueeze(-1), last.unsqueeze(-1))
                same = idx == last
                rows.add(pair, answers[:, 0], torch.zeros_like(idx), (~same).to(f64))
            if use_labels:
                levels = user.label_values(normalized[:, t : t + 1], generator=gens)[:, 0]
                rows.add(
                    torch.stack([idx, idx], -1),
                    torch.full_like(levels, int(AnswerType.LABEL)),
                    levels,
                    torch.ones(R, dtype=f64),
                )
            last = idx
    return values, normalized
