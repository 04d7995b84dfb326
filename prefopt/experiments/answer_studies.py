r"""Studies of ties and ordinal labels: does modelling every answer find better actions?

Simulated people answer "which do you prefer?" for the new action against the
previous one (``n = 1, b = 1``) with deterministic answers, except that they
are indifferent (a tie) when the normalized utilities differ by at most a band.
``study ties`` compares **ties dropped** (today's strict model: a tie gets
weight 0) with **ties modelled** (the ordered-probit / Rao-Kupper likelihood of
:mod:`prefopt.models.ordinal`, its band chosen per run every
:data:`REFIT_EVERY` trials by the Laplace evidence over :data:`BAND_GRID`).
``study ordinal``: the person also rates every executed action on a 5-level
scale (thresholds at normalized utilities 0.2, 0.4, 0.6, 0.8, label noise
0.05); **labels ignored** against **labels used** (a preset scale:
thresholds at the prior quantiles of the latent utility).

Two problems, each in lockstep over its runs (one batched Laplace solve per
trial, :mod:`prefopt.models.laplace`):

- ``cospar-2d``: the CoSpar 2-D functions on their 30 x 30 grid (run ``r``:
  function ``r``), preset :data:`~prefopt.models.presets.COSPAR_2D`; the next
  action maximizes one posterior draw over the grid (CoSpar, ``n = 1, b = 1``).
- ``linecospar-h6``: negated Hartmann 6 on :math:`[0, 1]^6` (actions on the 0.1
  lattice), preset :data:`~prefopt.models.presets.LINECOSPAR`; the draw is over
  the visited actions and a random line through the best of them (LineCoSpar,
  ``n = 1, b = 1``, no coactive feedback).

Posterior draws are pathwise: a prior draw :math:`f_0` on the candidates plus
:math:`K(C, X) \tilde A^\top (\hat\beta - S B^{-1}(S \tilde A f_0(X) + \epsilon))`,
whose covariance is exactly the Laplace posterior's.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import pandas as pd
import torch
from torch import Tensor

from prefopt.data import AnswerType, equal_points
from prefopt.exceptions import InputDataError
from prefopt.experiments.results import plot_learning_curves
from prefopt.models import laplace
from prefopt.models.ordinal import AnswerLikelihood, RowLink
from prefopt.models.presets import COSPAR_2D, LINECOSPAR, GPPreset
from prefopt.random import rand as prand
from prefopt.random import randn as prandn
from prefopt.simulation import SimulatedUser, hartmann, load_cospar_2d_objectives

if TYPE_CHECKING:
    from prefopt.experiments.studies import StudyResult

__all__ = [
    "BAND_GRID",
    "DEFAULT_BANDS",
    "REFIT_EVERY",
    "ordinal_study",
    "run_answer_study",
    "ties_study",
]

Progress = Callable[[int, int], None]

DEFAULT_BANDS = (0.02, 0.05, 0.1, 0.2)
"""Indifference bands of the simulated people, in normalized utility."""
BAND_GRID = (0.25, 0.5, 1.0, 2.0, 4.0, 8.0)
"""Candidate model bands, in units of the pair scale :math:`s` of the preset."""
REFIT_EVERY = 10
LABEL_THRESHOLDS = (0.2, 0.4, 0.6, 0.8)
LABEL_NOISE = 0.05
REPORT_TRIALS = (10, 25, 50, 150)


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


def _run(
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


def _frame(values: Tensor, normalized: Tensor, **columns: object) -> pd.DataFrame:
    R, T = values.shape
    frame = pd.DataFrame(
        {
            "run": torch.arange(R).repeat_interleave(T).numpy(),
            "trial": torch.arange(1, T + 1).repeat(R).numpy(),
            "value": values.reshape(-1).numpy(),
            "normalized_value": normalized.reshape(-1).numpy(),
        }
    )
    for i, (k, v) in enumerate(columns.items()):
        frame.insert(i, k, v)
    return frame


def _summary(frame: pd.DataFrame, trials: int, title: str, baseline: str) -> str:
    """Mean ± SE at the report trials per curve; the paired difference to ``baseline``."""
    marks = sorted({t for t in REPORT_TRIALS if t <= trials} | {trials})
    lines = [title, ""]
    keys = ["problem", "band"]
    for (prob, band), part in frame.groupby(keys, sort=False):
        lines.append(f"{prob}, indifference band {band:g}:" if band > 0 else f"{prob}:")
        wide = part[part.trial.isin(marks)].pivot_table(
            index=["run", "trial"], columns="method", values="normalized_value"
        )
        for method in part.method.unique():
            stats = wide[method].groupby("trial").agg(["mean", "sem"])
            cells = "  ".join(
                f"t{t}: {r['mean']:.3f} ± {r['sem']:.3f}" for t, r in stats.iterrows()
            )
            lines.append(f"  {method:15s} {cells}")
        for method in part.method.unique():
            if method == baseline:
                continue
            diff = (wide[method] - wide[baseline]).groupby("trial").agg(["mean", "sem"])
            verdicts = []
            for t, r in diff.iterrows():
                word = "neutral"
                if r["mean"] > 2 * r["sem"]:
                    word = "helps"
                elif r["mean"] < -2 * r["sem"]:
                    word = "hurts"
                verdicts.append(f"t{t}: {r['mean']:+.3f} ± {r['sem']:.3f} ({word})")
            lines.append(f"  {method} - {baseline}: " + "  ".join(verdicts))
        lines.append("")
    lines.append("(mean ± standard error over runs; helps/hurts: paired difference beyond 2 SE)")
    return "\n".join(lines)


def run_answer_study(
    name: str,
    runs: int = 100,
    *,
    trials: int = 150,
    bands: tuple[float, ...] = DEFAULT_BANDS,
    problems: tuple[str, ...] = ("cospar-2d", "linecospar-h6"),
    seed: int = 0,
    out: Path | None = None,
    progress: Progress | None = None,
) -> pd.DataFrame:
    """Run ``"ties"`` or ``"ordinal"``; write ``results.csv``, plots and ``summary.txt``.

    Args:
        name: ``"ties"`` (ties dropped / modelled, one block per band) or
            ``"ordinal"`` (labels ignored / used).
        runs: Runs per method (at most 100: one CoSpar function each).
        trials: Trials per run.
        bands: Indifference bands (normalized utility) of ``"ties"``.
        problems: Any of ``"cospar-2d"``, ``"linecospar-h6"``.
        seed: Seed; every method of a block sees the same first actions.
        out: Output folder (None: write nothing).
        progress: ``callback(done, total)`` over the method runs.

    Returns:
        The tidy table (``problem, band, method, run, trial, value, normalized_value``).

    Raises:
        InputDataError: On an unknown study or problem, or runs outside [1, 100].
    """
    if name not in ("ties", "ordinal"):
        raise InputDataError(f"answer study must be 'ties' or 'ordinal', got {name!r}")
    if not 1 <= runs <= 100:
        raise InputDataError(f"runs must be in [1, 100] (one CoSpar function each), got {runs}")
    available = _problems(runs)
    unknown = [p for p in problems if p not in available]
    if unknown:
        raise InputDataError(f"unknown problem {unknown[0]!r}; expected {sorted(available)}")
    if name == "ties":
        if not bands or any(not 0 < b < 1 for b in bands):
            raise InputDataError(f"bands must lie in (0, 1) (normalized utility), got {bands}")
        blocks = [
            (p, b, SimulatedUser(lambda v: v, link="deterministic", band=b))
            for p in problems
            for b in bands
        ]
        methods = (("ties dropped", False, False), ("ties modelled", True, False))
    else:
        user = SimulatedUser(
            lambda v: v,
            link="deterministic",
            label_thresholds=LABEL_THRESHOLDS,
            label_noise=LABEL_NOISE,
        )
        blocks = [(p, 0.0, user) for p in problems]
        methods = (("labels ignored", False, False), ("labels used", False, True))
    frames, done, total = [], 0, len(blocks) * len(methods)
    for prob, band, user in blocks:
        for method, ties, labels in methods:
            values, normalized = _run(
                available[prob],
                user,
                runs=runs,
                trials=trials,
                model_ties=ties,
                use_labels=labels,
                seed=seed,
            )
            frames.append(_frame(values, normalized, problem=prob, band=band, method=method))
            done += 1
            if progress is not None:
                progress(done, total)
    frame = pd.concat(frames, ignore_index=True)
    baseline = methods[0][0]
    summary = _summary(
        frame, trials, f"study {name} ({runs} runs, {trials} trials, seed {seed})", baseline
    )
    if out is not None:
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        columns = ["method", "run", "trial", "value", "normalized_value", "problem", "band"]
        frame[columns].to_csv(out / "results.csv", index=False)
        (out / "summary.txt").write_text(summary + "\n")
        for prob in problems:
            part = frame[frame.problem == prob].copy()
            part["curve"] = part.method + (
                ", band " + part.band.map("{:g}".format) if name == "ties" else ""
            )
            plot_learning_curves(
                part,
                out / f"learning_curves_{prob}.png",
                hue="curve",
                ylim=(0.0, 1.0),
                title=f"{name}: {prob} ({runs} runs)",
            )
    frame.attrs["summary"] = summary
    return frame


def _study(
    name: str, runs: int, trials: int, seed: int, out: Path | None, progress: Progress | None
) -> StudyResult:
    from prefopt.experiments.studies import StudyResult

    frame = run_answer_study(name, runs, trials=trials, seed=seed, out=out, progress=progress)
    files: list[Path] = []
    if out is not None:
        files = sorted(Path(out).iterdir())
    return StudyResult(frame, frame.attrs["summary"], files)


def ties_study(
    runs: int = 100,
    *,
    trials: int = 150,
    seed: int = 0,
    out: Path | None = None,
    progress: Progress | None = None,
) -> StudyResult:
    """``prefopt study ties``: ties dropped vs modelled over :data:`DEFAULT_BANDS`."""
    return _study("ties", runs, trials, seed, out, progress)


def ordinal_study(
    runs: int = 100,
    *,
    trials: int = 150,
    seed: int = 0,
    out: Path | None = None,
    progress: Progress | None = None,
) -> StudyResult:
    """``prefopt study ordinal``: labels ignored vs used."""
    return _study("ordinal", runs, trials, seed, out, progress)
